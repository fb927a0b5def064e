"""Image encoders for CPU training: the small CNN with a spatial softmax and ResNet-18 with GroupNorm (from scratch)
train on a padded image batch; robomimic's crop augmentation is random in training and a centre crop otherwise."""

from __future__ import annotations

import contextlib
import re
import time

import pytest
import torch
from lightning.pytorch.plugins.precision import MixedPrecision, Precision

from mtil.batch import MASK, pad_trajectories
from mtil.module import MTILModule
from mtil.nn.encoders import EncoderConfig, ImageEncoder, crop_frames


def padded_image_batch(size: int = 84, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    trajs = [{"obs": {"agentview": torch.randint(0, 256, (t, 3, size, size), generator=g, dtype=torch.uint8),
                      "eye_in_hand": torch.randint(0, 256, (t, 3, size, size), generator=g, dtype=torch.uint8),
                      "q": torch.randn(t, 3, generator=g)},
              "action": torch.randn(t, 2, generator=g), "index": i} for i, t in enumerate((6, 3))]
    return pad_trajectories(trajs)


@pytest.mark.parametrize("backbone, pool", [("small_cnn", "spatial_softmax"), ("resnet18", "spatial_softmax"),
                                            ("resnet18", "avg")])
def test_cpu_image_encoders_train_a_step_on_a_padded_batch(backbone, pool):
    torch.manual_seed(0)
    enc = EncoderConfig(image_backbone=backbone, pool=pool, crop=[76, 76], image_features=16, lowdim_hidden=8)
    module = MTILModule({"agentview": [3, 84, 84], "eye_in_hand": [3, 84, 84], "q": [3]}, 2, chunk_size=3,
                        backbone={"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8}, encoder=enc)
    module.policy.normalizer.set_stats({"action": {"mean": torch.zeros(2), "std": torch.ones(2)},
                                        "q": {"mean": torch.zeros(3), "std": torch.ones(3)}})
    if backbone == "resnet18":  # from scratch: GroupNorm throughout, no batch statistics
        norms = {type(m).__name__ for m in module.modules() if "Norm" in type(m).__name__}
        assert "BatchNorm2d" not in norms and "GroupNorm" in norms
    batch = padded_image_batch()
    assert not bool(batch[MASK].all())
    module.train()
    opt = torch.optim.AdamW(module.parameters(), lr=1e-3)
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    loss, *_ = module.model_step(batch)
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    changed = {n for n, p in module.named_parameters() if not torch.equal(p, before[n])}
    assert any("backbone" in n for n in changed) and any("pool.proj" in n for n in changed) == (pool == "spatial_softmax")


def test_crop_is_random_in_training_and_the_centre_otherwise():
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (64, 3, 84, 84), dtype=torch.uint8)
    centre = crop_frames(frames, (76, 76), random=False)
    assert torch.equal(centre, frames[:, :, 4:80, 4:80])
    rand = crop_frames(frames, (76, 76), random=True)
    offsets = set()
    for i in range(len(frames)):  # every random crop is a crop of its own frame
        hits = [(dy, dx) for dy in range(9) for dx in range(9) if torch.equal(rand[i], frames[i, :, dy:dy + 76, dx:dx + 76])]
        assert hits
        offsets.add(hits[0])
    assert len(offsets) > 10  # per frame, not one offset for the batch
    enc = ImageEncoder(EncoderConfig(image_backbone="small_cnn", pool="spatial_softmax", crop=[76, 76], image_features=8))
    enc.eval()
    a, b = enc(frames[:4]), enc(frames[:4])
    assert torch.equal(a, b) and torch.allclose(a, enc.proj(enc._features(frames[:4, :, 4:80, 4:80])))
    enc.train()
    assert not torch.equal(enc(frames[:4]), enc(frames[:4]))
    with pytest.raises(ValueError, match="larger than the frames"):
        enc(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_channels_last_gives_the_same_features():
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8)
    plain = ImageEncoder(EncoderConfig(image_backbone="resnet18", pool="spatial_softmax", image_features=8)).eval()
    fast = ImageEncoder(EncoderConfig(image_backbone="resnet18", pool="spatial_softmax", image_features=8,
                                      channels_last=True)).eval()
    fast.load_state_dict(plain.state_dict())
    assert fast.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(fast(frames), plain(frames), rtol=1e-4, atol=1e-5)


def test_a_cpu_fit_with_cameras_says_what_the_encoders_cost_before_the_first_step():
    from callbacks.eta import image_cost_note

    torch.manual_seed(0)
    module = MTILModule({"agentview": [3, 84, 84], "q": [3]}, 2, chunk_size=3,
                        backbone={"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8},
                        encoder=EncoderConfig(image_backbone="small_cnn", image_features=8, lowdim_hidden=8))
    module.train()

    class Data:
        class train_set:
            @staticmethod
            def lengths():
                return [50, 70]

    rng, state = torch.get_rng_state(), {k: v.clone() for k, v in module.state_dict().items()}
    note = image_cost_note(module, Data())
    assert note.startswith("images     ~") and "(1 camera, 84x84, forward + backward estimated)" in note and "120 time steps per epoch ~" in note
    assert torch.equal(torch.get_rng_state(), rng) and module.training  # nothing drawn, nothing changed
    assert all(torch.equal(v, module.state_dict()[k]) for k, v in state.items())
    lowdim = MTILModule({"q": [3]}, 2, chunk_size=3, backbone={"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8})
    assert image_cost_note(lowdim, Data()) is None

    # timed under the trainer's precision; a mixed precision slower than full precision says so (on a CPU without
    # bf16 instructions bf16 autocast was 12-14x slower: 389 s per step of the sequential insertion's image config)
    assert "forward + backward estimated, bf16-mixed)" in image_cost_note(module, Data(), MixedPrecision("bf16-mixed", "cpu"))

    class SlowMixed(Precision):
        precision = "bf16-mixed"

        @contextlib.contextmanager
        def forward_context(self):
            hooks = [enc.register_forward_hook(lambda *_: time.sleep(0.2)) for enc in module.policy.encoder.images.values()]
            try:
                yield
            finally:
                for hook in hooks:
                    hook.remove()

    slow = image_cost_note(module, Data(), SlowMixed()).splitlines()
    assert len(slow) == 2 and re.fullmatch(r" +bf16-mixed is \d+x slower than 32-true for these encoders on this cpu: "
                                           r"pass --trainer.precision 32-true", slow[1])
    assert len(image_cost_note(module, Data(), Precision()).splitlines()) == 1  # 32-true: nothing to compare


def test_a_padded_image_batch_trains_under_bf16_autocast():
    """``trainer.precision: bf16-mixed`` on a CPU: the masked image features keep autocast's dtype (a float
    buffer refused the bf16 features: ``Index put requires the source and destination dtypes match``)."""
    torch.manual_seed(0)
    enc = EncoderConfig(image_backbone="small_cnn", pool="spatial_softmax", crop=[76, 76], image_features=16, lowdim_hidden=8)
    module = MTILModule({"agentview": [3, 84, 84], "eye_in_hand": [3, 84, 84], "q": [3]}, 2, chunk_size=3,
                        backbone={"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8}, encoder=enc)
    module.policy.normalizer.set_stats({"action": {"mean": torch.zeros(2), "std": torch.ones(2)},
                                        "q": {"mean": torch.zeros(3), "std": torch.ones(3)}})
    module.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, *_ = module.model_step(padded_image_batch())
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for n, p in module.named_parameters() if "images" in n and p.requires_grad)


@pytest.mark.parametrize("config, data, frame, precision", [
    ("act_cpu.yaml", ["--data.init_args.data_dir", "data/cube96", "--data.init_args.num_episodes", "2"], (3, 96, 128), "bf16-mixed"),
    # 700-step episodes: its one step in fp32, as the hint at the start of a fit says on a CPU without bf16 instructions
    ("act_sequential_cpu.yaml", ["--data.init_args.data_dir", "data/seq96", "--data.init_args.num_episodes", "2",
                                 "--trainer.precision", "32-true"], (3, 96, 128), "32-true"),
    ("robomimic_lift_image.yaml", ["--data.init_args.path", "data/lift_image.hdf5",
                                   "--data.init_args.generate_episodes", "2"], (3, 84, 84), "bf16-mixed"),
])
def test_the_cpu_image_configs_generate_train_a_step_and_roll_out(workdir, config, data, frame, precision, capsys):
    """The image configs sized for a CPU (bf16 autocast, crops, spatial softmax): frames are generated at the
    training resolution (the configured region of the render), a step trains, and a rollout runs through the same
    encoder (the policy refuses frames of another shape)."""
    from conftest import REPO
    from mtil.cli import cli_main

    cli = cli_main(["fit", "--config", str(REPO / "conf" / config), "--trainer.logger", "false", "--trainer.max_steps", "1",
                    "--trainer.enable_progress_bar", "false", "--trainer.callbacks.episodes", "1",
                    "--trainer.callbacks.max_steps", "3", "--checkpoint.root_dir", "ck", *data])
    assert cli.trainer.global_step == 1 and cli.trainer.precision == precision
    cameras = {k: tuple(v) for k, v in cli.model.policy.obs_spec.items() if len(v) == 3}
    assert cameras and set(cameras.values()) == {frame}
    rollouts = next(cb for cb in cli.trainer.callbacks if type(cb).__name__ == "RolloutCallback")
    assert rollouts.last["completed"] == 1 and rollouts.last["errors"] == 0
    out = capsys.readouterr().out  # before the first batch: what its frames take; at the end: the measured peak
    assert re.search(r"memory     a batch of \d+ trajectories x \d+ steps holds [\d.]+ GB of frames; read in this process \(no workers\)", out)
    assert re.search(r"memory     peak [\d.]+ GB \(this process", out)
