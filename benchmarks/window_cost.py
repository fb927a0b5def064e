"""What a bounded history costs: backbone forward + backward on one (8, 700) batch of 128-d encodings (the
sequential-insertion low-dim config's size: 4 Mamba-2 layers, d_state 64, headdim 64), per history setting.

    python benchmarks/window_cost.py [--histories full window=1 window=10 window=10@64] [--threads 1] [--repeats 3]

A ``window=k`` history runs the backbone from a zero state over each step's own k-step window, so the batch
becomes B·L sequences of k steps; ``window=k@S`` runs only S random steps' windows per trajectory (what
``--model.sampled_steps S`` trains on). This prints the seconds per batch and the ratio to the full history.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]

from bench_scan import timed  # noqa: E402  (median seconds of repeated calls after a warm-up)
from mtil.losses import sample_steps  # noqa: E402
from mtil.nn.backbone import BackboneConfig  # noqa: E402
from mtil.policy import MTILPolicy  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--histories", nargs="+", default=["full", "window=1", "window=10", "window=10@64"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--length", type=int, default=700)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = BackboneConfig(d_model=128, n_layers=4, d_state=64, headdim=64)
    print(f"| history | s per ({args.batch}, {args.length}) batch, fwd+bwd | × full |\n|---|---:|---:|")
    base = None
    for history in args.histories:
        torch.manual_seed(0)
        kind, _, sampled = history.partition("@")
        backbone = MTILPolicy({"q": [21]}, 14, chunk_size=100, history=kind, backbone=cfg).backbone
        x = torch.randn(args.batch, args.length, cfg.d_model, requires_grad=True)
        real = torch.ones(args.batch, args.length, dtype=torch.bool)

        def run() -> None:
            y, _ = backbone(x, steps=sample_steps(real, int(sampled))) if sampled else backbone(x)
            y.square().mean().backward()

        seconds = timed(run, args.repeats, "cpu")
        base = seconds if history == "full" else base
        ratio = f"{seconds / base:.1f}" if base else "-"
        print(f"| {history} | {seconds:.2f} | {ratio} |", flush=True)


if __name__ == "__main__":
    main()
