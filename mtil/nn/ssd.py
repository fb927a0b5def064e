"""The Mamba-2 state-space dual (SSD) scan in plain PyTorch.

Three functions compute the same linear recurrence, per head h:

    state_t = exp(a_t) * state_{t-1} + x_t ⊗ b_t        # (P, N)
    y_t     = state_t @ c_t                               # (P,)

- ``ssd_chunked``: the parallel chunked algorithm of the Mamba-2 paper (Dao & Gu 2024, §6), used in training.
- ``ssd_step``: one step of the recurrence, used in control.
- ``ssd_sequential``: a slow loop over ``ssd_step``, kept as the executable specification the tests compare against.

Dims: b batch, l sequence, c chunks, s/t positions inside a chunk, h heads, p head dim, n state dim.
All accumulation is in fp32 whatever the input dtype; outputs come back in the input dtype.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


_MASKS: dict[tuple[int, int, str], Tensor] = {}


def tril_mask(t: int, diagonal: int, device: torch.device) -> Tensor:
    """``torch.tril`` of a (t, t) boolean ones matrix, built once per size, diagonal and device."""
    key = (t, diagonal, str(device))
    if key not in _MASKS:
        _MASKS[key] = torch.tril(torch.ones(t, t, dtype=torch.bool, device=device), diagonal=diagonal)
    return _MASKS[key]


def segsum(a: Tensor) -> Tensor:
    """Segment sums out[..., i, j] = a[..., j+1] + ... + a[..., i] for j <= i, and -inf above the diagonal.

    Built from masked cumulative sums of a single term rather than differences of a long cumulative sum,
    which would cancel catastrophically in fp32 over many terms (the scan across chunks uses it).
    """
    t = a.size(-1)
    a = a.unsqueeze(-1).expand(*a.shape, t)  # (..., t, t): a[..., i, j] = a_i
    a = a.masked_fill(~tril_mask(t, -1, a.device), 0.0)
    out = torch.cumsum(a, dim=-2)  # out[i, j] = sum_{k=j+1..i} a_k
    return out.masked_fill(~tril_mask(t, 0, a.device), float("-inf"))


class _BlockDecay(torch.autograd.Function):
    """exp(segsum(a)) with a hand-written backward: d a_cum_i = sum_j (G * L)_ij - sum_k (G * L)_ki, then the
    reversed cumulative sum over the block (autograd would keep the (t, t) difference in fp64 and reduce its
    broadcasts one by one)."""

    @staticmethod
    def forward(ctx, a: Tensor) -> Tensor:  # type: ignore[override]
        t = a.size(-1)
        a_cum = torch.cumsum(a.double(), dim=-1)
        decay = (a_cum.unsqueeze(-1) - a_cum.unsqueeze(-2)).float()  # (..., t, t)
        decay = decay.masked_fill_(~tril_mask(t, 0, a.device), float("-inf")).exp_()
        ctx.save_for_backward(decay)
        return decay

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (decay,) = ctx.saved_tensors
        gl = grad * decay  # zero above the diagonal, as decay is
        d_cum = gl.sum(-1) - gl.sum(-2)  # (..., t)
        return d_cum.flip(-1).cumsum(-1).flip(-1)  # d a_k = sum_{i >= k} d a_cum_i


def block_decay(a: Tensor) -> Tensor:
    """exp(segsum(a)) inside a block: out[..., i, j] = exp(a_{j+1} + ... + a_i) for j <= i, else 0, as the
    difference of cumulative sums (the fused Mamba-2 kernels' form) taken in fp64, so that strong decays over
    a long block cancel no digits (fp32 would lose |cumsum| * eps). It saves segsum's (t, t) cumulative sum and
    its reversed-cumsum backward, the largest element-wise cost of the scan on a CPU."""
    return _BlockDecay.apply(a)


def ssd_chunked(
    x: Tensor, a: Tensor, b: Tensor, c: Tensor, chunk_size: int, initial_state: Tensor | None = None,
    final_state: bool = True,
) -> tuple[Tensor, Tensor | None]:
    """Parallel SSD scan over a whole sequence.

    Args:
        x: (b, l, h, p) inputs, already multiplied by dt.
        a: (b, l, h) log-decays, i.e. A * dt (<= 0).
        b: (b, l, g, n) input projections; heads are split into g groups that share them (h % g == 0).
        c: (b, l, g, n) output projections.
        chunk_size: block length of the quadratic intra-chunk step.
        initial_state: (b, h, p, n) state before the first step, or None for zeros.
        final_state: False when the caller will not use the state after the last step (history windows): for a
            sequence of one block from a zero state, that state is then not computed, and None is returned for it.

    Returns:
        y: (b, l, h, p) outputs in x's dtype; the (b, h, p, n) fp32 state after the last step (None when it was
        not wanted and not computed).

    Extra dims: q heads per group (h = g * q), z chunk index on the inter-chunk scan. B and C are contracted per
    group, not per head, which is what keeps this affordable on a CPU.
    """
    out_dtype = x.dtype
    bsz, seqlen, nheads, headdim = x.shape
    ngroups, dstate = b.shape[2], b.shape[3]
    q = nheads // ngroups
    x, a, b, c = x.float(), a.float(), b.float(), c.float()
    chunk_size = min(chunk_size, seqlen)  # short sequences (history windows) need no padding to a full chunk
    pad = (-seqlen) % chunk_size
    if pad:
        # Zero input and zero log-decay: padded steps neither write to nor decay the state.
        x = F.pad(x, (0, 0, 0, 0, 0, pad))
        a = F.pad(a, (0, 0, 0, pad))
        b = F.pad(b, (0, 0, 0, 0, 0, pad))
        c = F.pad(c, (0, 0, 0, 0, 0, pad))
    nc, s = x.size(1) // chunk_size, chunk_size
    x = x.view(bsz, nc, s, ngroups, q, headdim)
    x_heads = x.permute(0, 3, 4, 1, 2, 5)  # (b, g, q, c, s, p)
    b = b.view(bsz, nc, s, ngroups, dstate).permute(0, 3, 1, 2, 4)  # (b, g, c, s, n)
    c = c.view(bsz, nc, s, ngroups, dstate).permute(0, 3, 1, 2, 4)  # (b, g, c, s, n)
    a = a.view(bsz, nc, s, ngroups, q).permute(0, 3, 4, 1, 2)  # (b, g, q, c, s)
    a_cum = torch.cumsum(a, dim=-1)  # (b, g, q, c, s)

    # 1. Intra-chunk outputs: the quadratic (attention-like) form inside each block.
    cb = c @ b.transpose(-1, -2)  # (b, g, c, t, s)
    scores = cb[:, :, None] * block_decay(a)  # (b, g, q, c, t, s)
    y_diag = scores @ x_heads  # (b, g, q, c, t, p)

    one_block = initial_state is None and nc == 1
    if one_block:
        # One block from a zero state (short history windows): nothing enters the block, so the output is the
        # intra-block part alone, and the final state (below, when wanted) is the block's own contribution.
        y = y_diag.permute(0, 3, 4, 1, 2, 5).reshape(bsz, s, nheads, headdim)[:, :seqlen]  # (b, c=1, t, g, q, p)
        if not final_state:
            return y.to(out_dtype), None

    # 2. Each chunk's own contribution to the state at its end.
    decay_to_end = torch.exp(a_cum[..., -1:] - a_cum)  # (b, g, q, c, s)
    xw = (x_heads * decay_to_end[..., None]).permute(0, 1, 3, 4, 2, 5).reshape(bsz, ngroups, nc, s, q * headdim)
    chunk_states = xw.transpose(-1, -2) @ b  # (b, g, c, q*p, n)

    # 3. Inter-chunk recurrence: carry the states across chunk boundaries (a short scan over c+1 entries).
    chunk_states = chunk_states.view(bsz, ngroups, nc, q, headdim * dstate).transpose(2, 3)  # (b, g, q, c, p*n)
    if one_block:
        return y.to(out_dtype), chunk_states[:, :, :, 0].reshape(bsz, nheads, headdim, dstate)
    if initial_state is None:
        init = chunk_states.new_zeros(bsz, ngroups, q, 1, headdim * dstate)
    else:
        init = initial_state.float().reshape(bsz, ngroups, q, 1, headdim * dstate)
    chunk_states = torch.cat([init, chunk_states], dim=3)  # (b, g, q, c+1, p*n)
    chunk_decay = torch.exp(segsum(F.pad(a_cum[..., -1], (1, 0))))  # (b, g, q, z=c+1, c+1)
    states = chunk_decay @ chunk_states  # (b, g, q, z, p*n)
    end_state = states[:, :, :, -1].reshape(bsz, nheads, headdim, dstate)
    states = states[:, :, :, :-1]  # state entering each chunk

    # 4. Inter-chunk outputs: what the state entering each chunk contributes to every position in it.
    states = states.view(bsz, ngroups, q, nc, headdim, dstate).permute(0, 1, 3, 5, 2, 4)  # (b, g, c, n, q, p)
    y_off = c @ states.reshape(bsz, ngroups, nc, dstate, q * headdim)  # (b, g, c, t, q*p)
    y_off = y_off.view(bsz, ngroups, nc, s, q, headdim) * torch.exp(a_cum).permute(0, 1, 3, 4, 2)[..., None]

    y = y_off + y_diag.permute(0, 1, 3, 4, 2, 5)  # (b, g, c, t, q, p)
    y = y.permute(0, 2, 3, 1, 4, 5).reshape(bsz, nc * s, nheads, headdim)[:, :seqlen]
    return y.to(out_dtype), end_state


def ssd_step(x: Tensor, a: Tensor, b: Tensor, c: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
    """One step of the recurrence.

    Args:
        x: (b, h, p) input times dt; a: (b, h) log-decay; b, c: (b, g, n) shared by groups of h // g heads;
        state: (b, h, p, n) fp32.

    Returns:
        y: (b, h, p) in x's dtype; the new fp32 state (b, h, p, n).
    """
    bsz, nheads, headdim = x.shape
    g, n = b.shape[1], b.shape[2]
    q = nheads // g
    # heads viewed as (g, q) so the group projections broadcast instead of being copied per head
    s = state.view(bsz, g, q, headdim, n) * torch.exp(a.float()).view(bsz, g, q, 1, 1)
    s = s + x.float().view(bsz, g, q, headdim, 1) * b.float().view(bsz, g, 1, 1, n)
    # one (q*p, n) @ (n, 1) product per group; a broadcast over q would be ~100x slower on CPU (MKL batch path)
    y = (s.view(bsz, g, q * headdim, n) @ c.float().view(bsz, g, n, 1)).view(bsz, nheads, headdim)  # (b, h, p)
    return y.to(x.dtype), s.view(bsz, nheads, headdim, n)


def ssd_sequential(
    x: Tensor, a: Tensor, b: Tensor, c: Tensor, initial_state: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Reference: ``ssd_step`` in a Python loop over time. Same arguments and returns as ``ssd_chunked``."""
    bsz, seqlen, nheads, headdim = x.shape
    state = (
        torch.zeros(bsz, nheads, headdim, b.size(-1), device=x.device, dtype=torch.float32)
        if initial_state is None
        else initial_state.float()
    )
    ys = []
    for t in range(seqlen):
        y, state = ssd_step(x[:, t], a[:, t], b[:, t], c[:, t], state)
        ys.append(y)
    return torch.stack(ys, dim=1), state
