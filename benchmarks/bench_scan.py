"""The Mamba-2 parallel pass against its matmul floor and against a Python loop over ``step``, per model size,
and ``step`` latency at batch 1.

    python benchmarks/bench_scan.py [--threads 2] [--repeats 5] [--device cpu] [--bf16] [--compile]

For each size (a single layer at d_model 128, the issue's small shape; the 4-layer d_model 256 backbone the
configs use; longer sequences with ``--lengths``) it prints, forward + backward:

- parallel: the layers' parallel pass (``forward``), median of ``--repeats`` calls;
- floor: the same layers' input and output projections alone (``nn.Linear`` forward + backward at the same
  shapes): the matmul work the algorithm cannot avoid, timed in the same run, with its GFLOP/s;
- ratio: parallel / floor;
- step loop: the same sequence through ``step`` one position at a time (what a step-by-step trainer does) and
  its speed-up over the parallel pass.

Then ``step`` of the 4-layer d_model 256 backbone at batch 1 (inference mode), the control loop's cost per
step. Prints Markdown; RESULTS.md keeps the table with the machine it ran on.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch
from torch import nn

from mtil.nn import BackboneConfig, MambaBackbone


def timed(fn, repeats: int, device: str) -> float:
    """Median seconds of ``repeats`` calls after one warm-up call."""
    return interleaved([fn], repeats, device)[0]


def interleaved(fns, repeats: int, device: str) -> list[float]:
    """Median seconds of each of ``fns``, called in turn ``repeats`` times after a warm-up of each: on a shared
    machine whose speed drifts, their ratio is then measured under the same conditions."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            if device == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device == "cuda":
                torch.cuda.synchronize()
            times[i].append(time.perf_counter() - t0)
    return [sorted(t)[len(t) // 2] for t in times]


SIZES = {  # short name -> (description, BackboneConfig arguments, batch, length)
    "small": ("1 layer, d_model 128, d_state 32, headdim 32, block 64", dict(d_model=128, n_layers=1, d_state=32, headdim=32, block_len=64), 4, 400),
    "default": ("4 layers, d_model 256 (defaults)", dict(d_model=256, n_layers=4), 8, 400),
}


def projections(model: MambaBackbone) -> list[tuple[nn.Linear, nn.Linear]]:
    return [(blk.mixer.in_proj, blk.mixer.out_proj) for blk in model.blocks]


def floor_fn(model: MambaBackbone, batch: int, length: int, device: str):
    """A call doing the projections' matmuls (forward + backward) at the layers' shapes, and their FLOPs."""
    pairs = projections(model)
    ins = [torch.randn(batch, length, p.in_features, device=device, requires_grad=True) for p, _ in pairs]
    mids = [torch.randn(batch, length, q.in_features, device=device, requires_grad=True) for _, q in pairs]
    flops = sum(3 * 2 * batch * length * (p.in_features * p.out_features + q.in_features * q.out_features) for p, q in pairs)

    def run() -> None:
        total = 0
        for (p, q), x, m in zip(pairs, ins, mids):
            total = total + p(x).sum() + q(m).sum()
        total.backward()

    return run, flops


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES), help="which sizes")
    p.add_argument("--no-step", action="store_true", help="leave out the step latency")
    p.add_argument("--lengths", type=int, nargs="*", default=[], help="extra sequence lengths for the 4-layer size")
    p.add_argument("--device", default="cpu")
    p.add_argument("--kernel", default="torch", choices=["auto", "torch", "mamba_ssm"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--bf16", action="store_true", help="run under torch.autocast(bfloat16), as --trainer.precision bf16-mixed")
    p.add_argument("--compile", action="store_true", help="the layers with compile: true (torch.compile)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.bf16:
        torch.autocast(args.device, dtype=torch.bfloat16).__enter__()
    sizes = {SIZES[k][0]: SIZES[k][1:] for k in args.sizes}
    for L in args.lengths:
        sizes[f"4 layers, d_model 256, L={L}"] = (dict(d_model=256, n_layers=4), 8, L)
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"device {args.device}, kernel {args.kernel}{', bf16 autocast' if args.bf16 else ', fp32'}"
          f"{', compiled' if args.compile else ''}\n")
    print("| size | batch x L | parallel fwd+bwd (ms) | projection floor (ms) | GFLOP/s | ratio | step loop (ms) | speed-up |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, (kw, batch, length) in sizes.items():
        torch.manual_seed(0)
        cfg = BackboneConfig(**kw, kernel=args.kernel, **({"compile": True} if args.compile else {}))
        model = MambaBackbone(cfg).to(args.device)
        x = torch.randn(batch, length, cfg.d_model, device=args.device, requires_grad=True)

        def parallel() -> None:
            y, _ = model(x)
            y.square().mean().backward()

        def loop() -> None:
            state = model.init_state(batch, device=args.device)
            ys = []
            for t in range(length):
                y, state = model.step(x[:, t], state)
                ys.append(y)
            torch.stack(ys, 1).square().mean().backward()

        floor, flops = floor_fn(model, batch, length, args.device)
        tf, tp = interleaved([floor, parallel], args.repeats, args.device)  # the same conditions for both
        tl = timed(loop, 1 if length > 400 else max(1, args.repeats // 2), args.device)
        print(f"| {name} | {batch} x {length} | {tp * 1e3:.1f} | {tf * 1e3:.1f} | {flops / tf / 1e9:.0f} | "
              f"{tp / tf:.2f}x | {tl * 1e3:.0f} | {tl / tp:.0f}x |", flush=True)

    if args.no_step:
        return
    torch.manual_seed(0)
    model = MambaBackbone(BackboneConfig(d_model=256, n_layers=4, kernel=args.kernel,
                                         **({"compile": True} if args.compile else {}))).to(args.device).eval()
    state = model.init_state(1, device=args.device)
    x1 = torch.randn(1, 256, device=args.device)
    with torch.inference_mode():
        for _ in range(20):
            _, state = model.step(x1, state)
        n = 500
        if args.device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(n):
            _, state = model.step(x1, state)
        if args.device == "cuda":
            torch.cuda.synchronize()
        dt = (time.perf_counter() - t0) / n
    print(f"\n`step` of the 4-layer d_model 256 backbone at batch 1 (inference mode, mean of {n}): {dt * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
