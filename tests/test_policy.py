import pytest
import torch

from mtil.nn import BackboneConfig, EncoderConfig
from mtil.policy import MTILPolicy

TOL = 1e-4


def policy(history="full", kind="mamba2", obs_spec=None, encoder=None):
    obs_spec = obs_spec or {"state": [5]}
    bb = BackboneConfig(kind=kind, d_model=32, n_layers=2, d_state=8, headdim=8, chunk_size=8)
    p = MTILPolicy(obs_spec, action_dim=3, chunk_size=4, history=history, backbone=bb, encoder=encoder or EncoderConfig(lowdim_hidden=32))
    stats = {"action": {"mean": torch.randn(3), "std": torch.rand(3) + 0.5}}
    stats.update({k: {"mean": torch.randn(s[0]), "std": torch.rand(s[0]) + 0.5} for k, s in obs_spec.items() if len(s) == 1})
    p.normalizer.set_stats(stats)
    return p.eval()


def rollout(p, obs, bsz, length):
    state = p.init_state(bsz)
    chunks = []
    for t in range(length):
        c, state = p.step({k: v[:, t] for k, v in obs.items()}, state)
        chunks.append(c)
    return torch.stack(chunks, 1)


@pytest.mark.parametrize("kind", ["mamba2", "transformer", "lstm"])
@pytest.mark.parametrize("history", ["full", "window=3", "window=1"])
def test_forward_equals_loop_of_step(kind, history):
    p = policy(history, kind)
    obs = {"state": torch.randn(2, 17, 5)}
    with torch.no_grad():
        pred, _ = p(obs)
    assert pred.shape == (2, 17, 4, 3)
    steps = rollout(p, obs, 2, 17)
    assert (p.normalizer.unnormalize_action(pred) - steps).abs().max() <= TOL


def test_image_policy_small_cnn_and_frame_chunks():
    spec = {"qpos": [4], "top": [3, 24, 32], "wrist": [3, 24, 32]}
    enc = EncoderConfig(lowdim_hidden=16, image_features=8, frame_chunk=5)
    p = policy(obs_spec=spec, encoder=enc)
    obs = {"qpos": torch.randn(2, 6, 4), "top": torch.randint(0, 255, (2, 6, 3, 24, 32), dtype=torch.uint8),
           "wrist": torch.randint(0, 255, (2, 6, 3, 24, 32), dtype=torch.uint8)}
    with torch.no_grad():
        pred, _ = p(obs)
    steps = rollout(p, obs, 2, 6)
    assert (p.normalizer.unnormalize_action(pred) - steps).abs().max() <= TOL
    # chunking the frames does not change the result
    p.encoder.images["top"].cfg.frame_chunk = 1000
    with torch.no_grad():
        pred_big, _ = p(obs)
    assert (pred_big - pred).abs().max() <= TOL


@pytest.mark.parametrize("frozen,checkpointing", [(True, False), (False, True)])
def test_timm_resnet18_frozen_or_checkpointed(frozen, checkpointing):
    spec = {"top": [3, 32, 32]}
    enc = EncoderConfig(image_backbone="resnet18", pretrained=False, frozen=frozen, checkpointing=checkpointing,
                        image_features=8, frame_chunk=4)
    p = policy(obs_spec=spec, encoder=enc).train()
    obs = {"top": torch.rand(2, 5, 3, 32, 32)}
    pred, _ = p(obs)
    pred.square().mean().backward()
    bb_grads = [q.grad for q in p.encoder.images["top"].backbone.parameters()]
    if frozen:
        assert all(g is None for g in bb_grads)
        assert not p.encoder.images["top"].backbone.training  # frozen batch-norm stays in eval mode
    else:
        assert any(g is not None and g.abs().sum() > 0 for g in bb_grads)
    assert p.encoder.images["top"].proj.weight.grad.abs().sum() > 0


def test_bad_observations_name_key_and_shape():
    p = policy()
    with pytest.raises(ValueError, match=r"missing"):
        p({"other": torch.randn(2, 3, 5)})
    with pytest.raises(ValueError, match=r"'state' should have shape \(B, L, 5\), got \(2, 3, 4\)"):
        p({"state": torch.randn(2, 3, 4)})
    with pytest.raises(ValueError, match=r"history must be"):
        policy(history="window=0")


def test_timm_vit_dinov2_builds_without_network():
    spec = {"top": [3, 28, 28]}
    enc = EncoderConfig(image_backbone="vit_small_patch14_dinov2", pretrained=False, frozen=True, image_features=8,
                        timm_kwargs={"img_size": 28})
    p = policy(obs_spec=spec, encoder=enc)
    with torch.no_grad():
        pred, _ = p({"top": torch.rand(1, 3, 3, 28, 28)})
    assert pred.shape == (1, 3, 4, 3) and torch.isfinite(pred).all()
