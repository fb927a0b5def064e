"""Rewrites of two parts of the Mamba-2 layer, timed against the forms the layer uses (issue scan-speed).

    python benchmarks/scan_variants.py [--threads 1] [--repeats 20]

- the causal depthwise convolution + SiLU: ``F.conv1d`` (the layer's) against d_conv shifted multiply-adds
  (``addcmul``), shifted multiplies and adds, and a multiply-sum over an ``unfold`` view;
- the in-block quadratic form: CᵀB per group times the (t, s) decay (``mtil.nn.ssd.block_decay``, the layer's)
  against the decay folded into C and B (C_t·exp(cum_t − m), B_s·exp(m − cum_s), one matmul per head and a
  lower-triangular mask; exact only while a block's decay range stays inside fp32's exponent).

Shapes: the issue's small layer (d_model 128 → d_inner 256, 8 heads of 32, d_state 32, block 64; batch 4,
L = 400). Each variant is checked against the layer's form, then forward + backward is timed, the variants
interleaved round by round so that they see the same machine speed; prints the median per variant.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from mtil.nn.ssd import block_decay, tril_mask  # noqa: E402


def conv_variants(batch: int, length: int, dim: int, width: int):
    w = torch.randn(dim, 1, width, requires_grad=True)
    bias = torch.randn(dim, requires_grad=True)

    def conv1d(x):  # the layer's form
        out = F.conv1d(x.transpose(1, 2), w, bias, padding=width - 1, groups=dim)[..., :length]
        return F.silu(out).transpose(1, 2)

    def addcmul(x):
        xp = F.pad(x, (0, 0, width - 1, 0))
        out = torch.addcmul(bias, xp[:, width - 1:], w[:, 0, width - 1])
        for k in range(width - 1):
            out = torch.addcmul(out, xp[:, k:k + length], w[:, 0, k])
        return F.silu(out)

    def shifted(x):
        xp = F.pad(x, (0, 0, width - 1, 0))
        out = bias + xp[:, width - 1:] * w[:, 0, width - 1]
        for k in range(width - 1):
            out = out + xp[:, k:k + length] * w[:, 0, k]
        return F.silu(out)

    def unfold(x):
        win = F.pad(x, (0, 0, width - 1, 0)).unfold(1, width, 1)  # (B, L, D, K)
        return F.silu((win * w[:, 0]).sum(-1) + bias)

    x = torch.randn(batch, length, dim, requires_grad=True)
    return {"conv1d (layer)": conv1d, "shifted addcmul": addcmul, "shifted mul + add": shifted,
            "unfold multiply-sum": unfold}, (x,)


def block_variants(batch: int, heads: int, chunks: int, block: int, dstate: int, headdim: int):
    def decay_matrix(c, b, a, x):  # the layer's form
        scores = (c @ b.transpose(-1, -2))[:, :, None] * block_decay(a)
        return scores @ x

    def folded(c, b, a, x):
        cum = torch.cumsum(a, dim=-1)
        m = cum[..., block // 2:block // 2 + 1].detach()  # centre the exponents
        cs = c[:, :, None] * torch.exp(cum - m)[..., None]
        bs = b[:, :, None] * torch.exp(m - cum)[..., None]
        return ((cs @ bs.transpose(-1, -2)) * tril_mask(block, 0, c.device)) @ x

    g = 1
    c = torch.randn(batch, g, chunks, block, dstate, requires_grad=True)
    b = torch.randn(batch, g, chunks, block, dstate, requires_grad=True)
    a = (-0.5 * torch.rand(batch, g, heads, chunks, block)).requires_grad_()  # decays of an untrained layer
    x = torch.randn(batch, g, heads, chunks, block, headdim, requires_grad=True)
    return {"C^T B x decay (layer)": decay_matrix, "decay folded into C, B": folded}, (c, b, a, x)


def measure(name: str, variants: dict, inputs: tuple, repeats: int) -> None:
    ref_fn = next(iter(variants.values()))
    ref = ref_fn(*inputs)
    grad = torch.randn_like(ref)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for key, fn in variants.items():
        err = (fn(*inputs) - ref).abs().max().item() / ref.abs().max().item()
        if err > 1e-4:
            raise SystemExit(f"{name}: {key} differs from the layer's form by {err:.2e} (relative)")
    for _ in range(repeats):
        for key, fn in variants.items():
            t0 = time.perf_counter()
            fn(*inputs).backward(grad)
            times[key].append(time.perf_counter() - t0)
    base = statistics.median(next(iter(times.values())))
    print(f"\n{name}: forward + backward, median of {repeats}")
    print("| variant | ms | vs the layer's |\n|---|---:|---:|")
    for key, ts in times.items():
        med = statistics.median(ts)
        print(f"| {key} | {med * 1e3:.1f} | {med / base:.2f}× |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"scan variants: {args.threads} thread(s), torch {torch.__version__}")
    measure("causal depthwise conv + SiLU, (4, 400, 320), width 4", *conv_variants(4, 400, 320, 4), args.repeats)
    measure("in-block quadratic form, 4 × 8 heads × 7 blocks of 64, d_state 32, headdim 32",
            *block_variants(4, 8, 7, 64, 32, 32), args.repeats)


if __name__ == "__main__":
    main()
