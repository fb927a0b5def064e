"""Parallel chunked scan vs a Python loop over ``step`` (what a step-by-step trainer does), and ``step`` latency.

    python benchmarks/bench_scan.py [--lengths 100 400 1600] [--device cpu]

Prints a Markdown table; paste it into benchmarks/RESULTS.md with the machine it ran on.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from mtil.nn import BackboneConfig, MambaBackbone


def timed(fn, repeats: int, device: str) -> float:
    """Median seconds of ``repeats`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--lengths", type=int, nargs="+", default=[100, 400, 1600])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="cpu")
    p.add_argument("--kernel", default="torch", choices=["auto", "torch", "mamba_ssm"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--bf16", action="store_true", help="run under torch.autocast(bfloat16), as --trainer.precision bf16-mixed")
    args = p.parse_args()
    if args.bf16:
        torch.autocast(args.device, dtype=torch.bfloat16).__enter__()
    torch.manual_seed(0)
    cfg = BackboneConfig(d_model=256, n_layers=4, kernel=args.kernel)
    model = MambaBackbone(cfg).to(args.device)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"device {args.device}, kernel {args.kernel}{', bf16 autocast' if args.bf16 else ', fp32'}; 4-layer Mamba-2 d_model=256 ({n_params / 1e6:.2f} M params), batch {args.batch}\n")
    print("| L | parallel fwd+bwd (s) | step loop fwd+bwd (s) | speed-up |")
    print("|---:|---:|---:|---:|")
    for L in args.lengths:
        x = torch.randn(args.batch, L, cfg.d_model, device=args.device, requires_grad=True)

        def parallel() -> None:
            y, _ = model(x)
            y.square().mean().backward()

        def loop() -> None:
            state = model.init_state(args.batch, device=args.device)
            ys = []
            for t in range(L):
                y, state = model.step(x[:, t], state)
                ys.append(y)
            torch.stack(ys, 1).square().mean().backward()

        tp = timed(parallel, args.repeats, args.device)
        tl = timed(loop, 1 if L > 400 else args.repeats, args.device)
        print(f"| {L} | {tp:.4f} | {tl:.3f} | {tl / tp:.0f}x |", flush=True)

    model.eval()
    state = model.init_state(1, device=args.device)
    x1 = torch.randn(1, cfg.d_model, device=args.device)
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
    print(f"\n`step` latency at batch 1 (inference mode, mean of {n}): {dt * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
