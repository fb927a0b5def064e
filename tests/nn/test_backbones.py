"""The three backbones (and the history window) pass the same interface tests."""

import pytest
import torch

from mtil.nn import BackboneConfig, WindowedBackbone, build_backbone

KINDS = ["mamba2", "transformer", "lstm"]
TOL = 1e-4


def make(kind: str, **kw):
    cfg = BackboneConfig(kind=kind, d_model=32, n_layers=2, d_state=8, headdim=8, block_len=8, n_heads=4, **kw)
    return build_backbone(cfg).eval()


def step_loop(model, x, state):
    ys = []
    for t in range(x.size(1)):
        y, state = model.step(x[:, t], state)
        ys.append(y)
    return torch.stack(ys, 1), state


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("mlp_ratio", [0.0, 2.0])
def test_forward_equals_step_loop(kind, mlp_ratio):
    model = make(kind, mlp_ratio=mlp_ratio)
    x = torch.randn(3, 21, 32)
    with torch.no_grad():
        y, _ = model(x)
        y_ref, _ = step_loop(model, x, model.init_state(3))
    assert y.shape == (3, 21, 32)
    assert (y - y_ref).abs().max() <= TOL


@pytest.mark.parametrize("kind", KINDS)
def test_state_carries_across_pieces(kind):
    model = make(kind)
    x = torch.randn(2, 30, 32)
    with torch.no_grad():
        y, _ = model(x)
        y1, s = model(x[:, :11])
        y2, _ = model(x[:, 11:], s)
    assert (torch.cat([y1, y2], 1) - y).abs().max() <= TOL


@pytest.mark.parametrize("kind", KINDS)
def test_causal_and_gradient_through_time(kind):
    model = make(kind).train()
    x = torch.randn(2, 16, 32, requires_grad=True)
    y, _ = model(x)
    y[:, -1].sum().backward()
    assert x.grad[:, 0].abs().sum() > 0
    x2 = x.detach().clone()
    x2[:, 10:] += 5.0  # the future must not change the past
    with torch.no_grad():
        a, _ = model.eval()(x.detach())
        b, _ = model(x2)
    assert (a[:, :10] - b[:, :10]).abs().max() <= TOL


@pytest.mark.parametrize("kind", KINDS)
def test_bad_input(kind):
    model = make(kind)
    with pytest.raises(ValueError, match=r"d_model=32, got \(2, 5, 31\)"):
        model(torch.randn(2, 5, 31))
    with pytest.raises(ValueError):
        model.step(torch.randn(3, 32), model.init_state(2))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [1, 4])
def test_window_equals_each_window_from_zero_state(kind, k):
    base = make(kind)
    model = WindowedBackbone(base, k).eval()
    x = torch.randn(2, 13, 32)
    with torch.no_grad():
        y, _ = model(x)
        y_step, _ = step_loop(model, x, model.init_state(2))
        for t in range(13):
            idx = [max(i, 0) for i in range(t - k + 1, t + 1)]  # before step k-1 the first frame repeats
            ref, _ = base(x[:, idx])
            assert (y[:, t] - ref[:, -1]).abs().max() <= TOL, t
    assert (y - y_step).abs().max() <= TOL
    # and the output at t does not depend on anything older than t-k+1
    x2 = x.clone()
    x2[:, :5] += 3.0
    with torch.no_grad():
        y2, _ = model(x2)
    assert (y2[:, 5 + k - 1 :] - y[:, 5 + k - 1 :]).abs().max() <= TOL


def test_kind_is_a_config_field():
    assert type(make("lstm")).__name__ == "LSTMBackbone"
    with pytest.raises(ValueError, match="n_heads"):
        BackboneConfig(kind="transformer", d_model=30, n_heads=4)
