import pytest
import torch

from mtil.nn import Mamba2
from mtil.nn.ssd import ssd_chunked, ssd_sequential

TOL = 1e-4

SHAPES = [
    # batch, length, d_model, d_state, headdim, block_len, ngroups
    (1, 64, 32, 16, 8, 16, 1),
    (3, 45, 32, 16, 8, 16, 1),  # L not a multiple of block_len
    (2, 7, 48, 8, 16, 64, 1),  # L shorter than one chunk
    (2, 100, 64, 32, 32, 32, 2),  # two groups
    (4, 33, 16, 4, 4, 8, 1),
]


def loop(m: Mamba2, x: torch.Tensor, state):
    ys = []
    for t in range(x.size(1)):
        y, state = m.step(x[:, t], state)
        ys.append(y)
    return torch.stack(ys, 1), state


def random_state(m: Mamba2, batch: int):
    s = m.init_state(batch)
    return s._replace(conv=torch.randn_like(s.conv), ssm=torch.randn_like(s.ssm))


@pytest.mark.parametrize("b,l,d,n,p,cs,g", SHAPES)
def test_forward_equals_step_recurrence(b, l, d, n, p, cs, g):
    m = Mamba2(d, d_state=n, headdim=p, block_len=cs, ngroups=g)
    x = torch.randn(b, l, d)
    s0 = random_state(m, b)
    with torch.no_grad():
        y, s = m(x, s0)
        y_ref, s_ref = loop(m, x, s0)
    assert (y - y_ref).abs().max() <= TOL
    assert (s.ssm - s_ref.ssm).abs().max() <= TOL
    assert (s.conv - s_ref.conv).abs().max() <= TOL


def test_ssd_chunked_matches_sequential_reference():
    b, l, h, p, n, g = 2, 50, 4, 8, 6, 2
    x, a = torch.randn(b, l, h, p), -torch.rand(b, l, h) * 2
    bb, cc, s0 = torch.randn(b, l, g, n), torch.randn(b, l, g, n), torch.randn(b, h, p, n)
    for cs in (1, 7, 16, 64):
        y, f = ssd_chunked(x, a, bb, cc, cs, s0)
        y_ref, f_ref = ssd_sequential(x, a, bb, cc, s0)
        assert (y - y_ref).abs().max() <= TOL and (f - f_ref).abs().max() <= TOL, cs


def test_from_a_zero_state_the_short_path_matches_the_reference():
    """initial_state None (a fresh sequence, e.g. a history window): one block skips the inter-block terms."""
    b, h, p, n, g = 3, 4, 8, 6, 2
    for l, cs in ((1, 64), (10, 64), (10, 10), (50, 16)):
        x, a = torch.randn(b, l, h, p), -torch.rand(b, l, h) * 2
        bb, cc = torch.randn(b, l, g, n), torch.randn(b, l, g, n)
        y, f = ssd_chunked(x, a, bb, cc, cs, None)
        y_ref, f_ref = ssd_sequential(x, a, bb, cc, torch.zeros(b, h, p, n))
        assert (y - y_ref).abs().max() <= TOL and (f - f_ref).abs().max() <= TOL, (l, cs)
    m = Mamba2(32, d_state=16, headdim=8, block_len=64)
    x = torch.randn(2, 9, 32)
    with torch.no_grad():
        y, s = m(x)
        y_ref, s_ref = loop(m, x, m.init_state(2))
    assert (y - y_ref).abs().max() <= TOL and (s.ssm - s_ref.ssm).abs().max() <= TOL


def test_outputs_without_the_end_state_equal_forward_values_and_gradients():
    """``outputs`` (a history window's path: no end state, one step's conv from its last tap) computes forward's
    y, gradients too, for one-step and multi-step sequences; the scan then returns no state."""
    from mtil.nn import BackboneConfig, MambaBackbone

    torch.manual_seed(0)
    b, h, p, n, g = 3, 4, 8, 6, 2
    x, a = torch.randn(b, 5, h, p), -torch.rand(b, 5, h)
    bb, cc = torch.randn(b, 5, g, n), torch.randn(b, 5, g, n)
    y, f = ssd_chunked(x, a, bb, cc, 64, None, final_state=False)
    assert f is None and (y - ssd_chunked(x, a, bb, cc, 64, None)[0]).abs().max() == 0
    backbone = MambaBackbone(BackboneConfig(d_model=32, n_layers=2, d_state=8, headdim=8, block_len=16))
    for layer in (backbone.blocks[0].mixer, backbone):
        for length in (1, 7):
            xa = torch.randn(40, length, 32, requires_grad=True)
            xb = xa.detach().clone().requires_grad_()
            ya, yb = layer(xa)[0], layer.outputs(xb)
            assert (ya - yb).abs().max() <= TOL, (type(layer).__name__, length)
            layer.zero_grad()
            ya.square().mean().backward()
            grads = [q.grad.clone() for q in layer.parameters()]
            layer.zero_grad()
            yb.square().mean().backward()
            assert (xa.grad - xb.grad).abs().max() <= TOL
            for (name, q), ga in zip(layer.named_parameters(), grads):
                assert (q.grad - ga).abs().max() <= 1e-4 * (1 + ga.abs().max()), (name, length)


def test_long_sequence_strong_decay_is_finite():
    """The segment sums must not overflow: large dt*A over a long sequence."""
    b, l, h, p, n = 1, 2048, 2, 4, 4
    x, a = torch.randn(b, l, h, p), -torch.rand(b, l, h) * 20
    bb, cc = torch.randn(b, l, 1, n), torch.randn(b, l, 1, n)
    y, f = ssd_chunked(x, a, bb, cc, 256)
    y_ref, f_ref = ssd_sequential(x, a, bb, cc)
    assert torch.isfinite(y).all() and (y - y_ref).abs().max() <= TOL


def test_split_sequence_carrying_state_equals_one_pass():
    m = Mamba2(32, d_state=16, headdim=8, block_len=16)
    x = torch.randn(2, 70, 32)
    with torch.no_grad():
        y, s = m(x)
        y1, s1 = m(x[:, :23])
        y2, s2 = m(x[:, 23:], s1)
    assert (torch.cat([y1, y2], 1) - y).abs().max() <= TOL
    assert (s2.ssm - s.ssm).abs().max() <= TOL and (s2.conv - s.conv).abs().max() <= TOL


def test_every_parameter_gets_gradient_and_gradient_flows_through_time():
    m = Mamba2(32, d_state=16, headdim=8, block_len=16)
    x = torch.randn(2, 40, 32, requires_grad=True)
    y, _ = m(x)
    y[:, -1].square().sum().backward()
    for name in ("A_log", "dt_bias", "D", "conv1d.weight", "conv1d.bias", "in_proj.weight", "out_proj.weight", "norm.weight"):
        grad = m.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, name
    # the loss at the last step depends on the input at step 0: the state carries gradient across 39 steps
    assert x.grad[:, 0].abs().sum() > 0


def test_init_follows_upstream():
    m = Mamba2(64, headdim=16, dt_min=0.001, dt_max=0.1)
    a = torch.exp(m.A_log)
    assert ((a >= 1) & (a <= 16)).all()
    dt = torch.nn.functional.softplus(m.dt_bias)
    assert ((dt >= 1e-4 * 0.999) & (dt <= 0.1 * 1.001)).all()
    assert torch.equal(m.D, torch.ones_like(m.D))


def test_bad_input_names_shapes():
    with pytest.raises(ValueError, match=r"d_model \* expand = 30 \* 2 = 60 is not divisible by headdim=16"):
        Mamba2(30, headdim=16)
    m = Mamba2(32, d_state=16, headdim=8)
    with pytest.raises(ValueError, match=r"expected x of shape \(B, L, d_model\) with d_model=32, got \(2, 5, 31\)"):
        m(torch.randn(2, 5, 31))
    with pytest.raises(ValueError, match=r"got \(2, 32\)"):
        m(torch.randn(2, 32))
    with pytest.raises(ValueError, match=r"\(B, d_model\)"):
        m.step(torch.randn(2, 1, 32), m.init_state(2))
    with pytest.raises(ValueError, match=r"expected conv=\(3, 96, 3\), ssm=\(3, 8, 8, 16\)"):
        m.step(torch.randn(3, 32), m.init_state(2))
    other = Mamba2(32, d_state=8, headdim=8)
    with pytest.raises(ValueError, match="do not match"):
        m(torch.randn(2, 4, 32), other.init_state(2))


def test_forcing_mamba_ssm_without_it_is_an_error():
    from mtil.nn.mamba2 import HAS_MAMBA_SSM

    if HAS_MAMBA_SSM:
        pytest.skip("mamba_ssm is installed here; the error path needs it absent")
    with pytest.raises(ValueError, match="mamba_ssm"):
        Mamba2(32, headdim=8, kernel="mamba_ssm")


def _has_fused() -> bool:
    from mtil.nn.mamba2 import HAS_MAMBA_SSM

    return HAS_MAMBA_SSM and torch.cuda.is_available()


@pytest.mark.gpu
@pytest.mark.skipif(not _has_fused(), reason="needs CUDA and mamba_ssm (the fused path it checks)")
def test_fused_mamba_ssm_path_agrees_with_the_pytorch_scan_forward_and_backward():
    torch.manual_seed(0)
    m = Mamba2(64, d_state=32, headdim=16, block_len=32).cuda()
    x = torch.randn(2, 100, 64, device="cuda")
    s0 = random_state(m, 2)

    def run(kernel):
        m.kernel = kernel
        m.zero_grad(set_to_none=True)
        xi = x.clone().requires_grad_(True)
        y, s = m(xi, s0)
        (y.square().mean() + s.ssm.square().mean()).backward()
        return y.detach(), s, xi.grad, {n: p.grad.clone() for n, p in m.named_parameters()}

    y_f, s_f, gx_f, gp_f = run("mamba_ssm")
    y_t, s_t, gx_t, gp_t = run("torch")
    assert (y_f - y_t).abs().max() <= 1e-3 and (s_f.ssm - s_t.ssm).abs().max() <= 1e-3
    assert (gx_f - gx_t).abs().max() <= 1e-3
    for n in gp_t:
        assert (gp_f[n] - gp_t[n]).abs().max() <= 1e-2 * max(1.0, float(gp_t[n].abs().max())), n
    with torch.no_grad():
        m.kernel = "mamba_ssm"
        step_f = m.step(x[:, 0], s0)
        m.kernel = "torch"
        step_t = m.step(x[:, 0], s0)
    assert (step_f[0] - step_t[0]).abs().max() <= 1e-3


def test_compiled_parallel_pass_and_step_equal_the_eager_ones():
    """``compile: true`` (torch.compile of each layer's parallel pass and of the backbone's whole step) computes
    what the eager code does, gradients too; without a C++ compiler on a CPU it refuses with what to do."""
    import shutil

    from mtil.nn import BackboneConfig, MambaBackbone

    torch.manual_seed(0)
    kw = dict(d_model=32, n_layers=2, d_state=8, headdim=8, block_len=16, kernel="torch")
    eager = MambaBackbone(BackboneConfig(**kw))
    compiled = MambaBackbone(BackboneConfig(**kw, compile=True))
    compiled.load_state_dict(eager.state_dict())
    x = torch.randn(2, 40, 32)
    if not any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        with pytest.raises(RuntimeError, match="needs a C\\+\\+ compiler"):
            compiled(x)
        return
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, sa = eager(xa)
    yb, sb = compiled(xb)
    assert (ya - yb).abs().max() <= TOL
    assert all((p.ssm - q.ssm).abs().max() <= TOL for p, q in zip(sa.layers, sb.layers))
    ya.square().mean().backward()
    yb.square().mean().backward()
    assert (xa.grad - xb.grad).abs().max() <= TOL
    for (name, pa), pb in zip(eager.named_parameters(), compiled.parameters()):
        assert (pa.grad - pb.grad).abs().max() <= 1e-4 * (1 + pa.grad.abs().max()), name
    with torch.inference_mode():  # and the control loop's step
        state_a, state_b = eager.init_state(2), compiled.init_state(2)
        for t in range(3):
            ya, state_a = eager.step(x[:, t], state_a)
            yb, state_b = compiled.step(x[:, t], state_b)
            assert (ya - yb).abs().max() <= TOL


def test_block_decay_and_its_gradient_equal_the_segment_sums():
    """The in-block decay (difference of fp64 cumulative sums, hand-written backward) against exp(segsum) and
    autograd, in float64, strong decays included."""
    from mtil.nn.ssd import block_decay, segsum

    torch.manual_seed(0)
    for scale in (0.5, 20.0):
        a = (-torch.rand(2, 3, 64, dtype=torch.float64) * scale).requires_grad_()
        g = torch.randn(2, 3, 64, 64, dtype=torch.float64)
        ref = torch.exp(segsum(a))
        (ref * g).sum().backward()
        grad_ref, a.grad = a.grad.clone(), None
        out = block_decay(a.float())
        (out.double() * g).sum().backward()
        assert (out.double() - ref).abs().max() < 1e-6
        assert (a.grad - grad_ref).abs().max() < 1e-4 * (1 + grad_ref.abs().max())
