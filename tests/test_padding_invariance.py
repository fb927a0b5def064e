"""Padded frames never reach a real step: the image backbones see only the valid frames of a padded batch, and
trainable batch norms are frozen or group norms by default (ACT, robomimic). Checked in train mode, where a
batch norm over every frame would mix the padding into the real steps' features."""

from __future__ import annotations

import pytest
import torch

from mtil.batch import ACTION, MASK, OBS, pad_trajectories
from mtil.module import MTILModule
from mtil.nn.encoders import EncoderConfig, ImageEncoder

ENCODERS = [
    ("small_cnn", "auto"),
    ("resnet18", "auto"),       # not pretrained here: GroupNorm, as robomimic
    ("resnet18", "frozen_bn"),  # ACT's frozen statistics
    ("resnet18", "batch"),      # train-mode batch statistics, over the valid frames only
]


def batch_with_padding(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    trajs = [{"obs": {"cam": torch.randint(0, 256, (t, 3, 32, 32), generator=g, dtype=torch.uint8),
                      "q": torch.randn(t, 2, generator=g)},
              "action": torch.randn(t, 2, generator=g), "index": i} for i, t in enumerate((7, 4, 2))]
    return pad_trajectories(trajs)


def loss_and_grads(module, batch):
    module.zero_grad(set_to_none=True)
    loss, *_ = module.model_step(batch)
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("backbone, norm", ENCODERS)
def test_changing_padded_frames_changes_no_loss_or_gradient(backbone, norm):
    torch.manual_seed(0)
    module = MTILModule({"cam": [3, 32, 32], "q": [2]}, 2, chunk_size=3,
                        backbone={"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8},
                        encoder=EncoderConfig(image_backbone=backbone, norm=norm, image_features=8, lowdim_hidden=8))
    module.policy.normalizer.set_stats({"action": {"mean": torch.zeros(2), "std": torch.ones(2)},
                                        "q": {"mean": torch.zeros(2), "std": torch.ones(2)}})
    module.train()
    batch = batch_with_padding()
    assert not bool(batch[MASK].all())  # there is padding
    loss_a, grads_a = loss_and_grads(module, batch)
    noisy = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in batch.items()}
    noisy[OBS] = dict(batch[OBS])
    cam = batch[OBS]["cam"].clone()
    cam[~batch[MASK]] = torch.randint(0, 256, cam[~batch[MASK]].shape, dtype=torch.uint8)
    noisy[OBS]["cam"] = cam
    loss_b, grads_b = loss_and_grads(module, noisy)
    assert torch.equal(loss_a, loss_b)
    assert grads_a.keys() == grads_b.keys()
    for n in grads_a:
        torch.testing.assert_close(grads_a[n], grads_b[n], rtol=0, atol=0, msg=n)


def test_auto_norm_follows_act_and_robomimic():
    def norms(cfg):
        return {type(m).__name__ for m in ImageEncoder(cfg).backbone.modules() if "Norm" in type(m).__name__}

    assert norms(EncoderConfig(image_backbone="resnet18")) == {"GroupNorm"}  # trained from scratch: robomimic
    assert norms(EncoderConfig(image_backbone="resnet18", norm="frozen_bn")) == {"FrozenBatchNorm2d"}
    assert EncoderConfig(image_backbone="resnet18", pretrained=True).resolved_norm == "frozen_bn"  # ACT
    with pytest.raises(ValueError, match="twice"):
        EncoderConfig(norm="batch", checkpointing=True)


def test_padding_costs_no_encoder_compute():
    enc = ImageEncoder(EncoderConfig(image_backbone="small_cnn", image_features=4))
    seen = []
    enc.backbone.register_forward_hook(lambda m, args, out: seen.append(args[0].shape[0]))
    batch = batch_with_padding()
    out = enc(batch[OBS]["cam"], mask=batch[MASK])
    lengths = batch[MASK].sum(1).tolist()
    assert seen == [n for n in lengths if n] and out.shape == (3, 7, 4)  # one pass per trajectory's real steps
    assert bool((out[~batch[MASK]] == 0).all())
    # chunks never exceed frame_chunk, and a mask with holes (not the batch layout) encodes the same real frames
    enc.cfg.frame_chunk = 2
    seen.clear()
    assert torch.allclose(enc(batch[OBS]["cam"], mask=batch[MASK]), out, atol=1e-6) and max(seen) <= 2
    holes = batch[MASK].clone()
    holes[0, 0] = False
    gathered = enc(batch[OBS]["cam"], mask=holes)
    assert torch.allclose(gathered[holes], out[holes], atol=1e-6) and bool((gathered[0, 0] == 0).all())


def _collate_in_worker(items):
    from torch.utils.data import get_worker_info

    batch = pad_trajectories(items)
    batch["allocated_shared"] = torch.tensor([get_worker_info() is not None and batch[OBS]["cam"].is_shared()])
    return batch


class _Trajectories(torch.utils.data.Dataset):
    def __len__(self):
        return 3

    def __getitem__(self, i):
        n = 2 + i
        return {OBS: {"cam": torch.full((n, 3, 4, 4), i + 1, dtype=torch.uint8), "q": torch.full((n, 2), float(i))},
                ACTION: torch.ones(n, 1), "index": i}


def test_a_worker_pads_straight_into_shared_memory_and_the_batch_is_the_same():
    """In a data-loader worker the padded batch is allocated in shared memory (handing it over copies nothing);
    its values, padding zeros included, equal the main process's collate."""
    from torch.utils.data import DataLoader

    here = pad_trajectories([_Trajectories()[i] for i in range(3)])
    there = next(iter(DataLoader(_Trajectories(), batch_size=3, collate_fn=_collate_in_worker, num_workers=1)))
    assert bool(there.pop("allocated_shared")) and not here[OBS]["cam"].is_shared()
    for key in ("cam", "q"):
        assert torch.equal(here[OBS][key], there[OBS][key])
    assert int(here[OBS]["cam"][0, 2:].sum()) == 0 and torch.equal(here[MASK], there[MASK])


def test_resized_episodes_are_read_block_by_block_with_the_same_frames(tmp_path):
    """A resized camera is read and resized FRAME_BLOCK frames at a time (a 480x640 episode never sits in
    memory as floats); the frames equal resizing the whole episode at once, for whole episodes and windows."""
    import numpy as np

    from datamodules.base import resize_frames
    from datamodules.episodes import FRAME_BLOCK, EpisodeDataset, write_episode

    n = 2 * FRAME_BLOCK + 7
    frames = np.random.default_rng(0).integers(0, 256, (n, 30, 40, 3), dtype=np.uint8)
    path = write_episode(tmp_path / "episode_0.hdf5", np.zeros((n, 2)), {"q": np.zeros((n, 3))}, {"top": frames}, compression="gzip")
    whole = resize_frames(frames, (15, 20))
    ds = EpisodeDataset([path], ["q"], ["top"], 2, image_size=(15, 20))
    assert torch.equal(ds[0][OBS]["top"], whole) and ds[0][OBS]["top"].shape == (n, 3, 15, 20)
    steps = np.array([3, 3, 70, n - 1])
    assert torch.equal(ds.read_steps(0, steps)[OBS]["top"], whole[torch.from_numpy(steps)])
    same = EpisodeDataset([path], ["q"], ["top"], 2)  # not resized: the stored frames, channels first
    assert torch.equal(same[0][OBS]["top"], torch.from_numpy(frames).permute(0, 3, 1, 2))
