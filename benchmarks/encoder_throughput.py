"""Image-encoder throughput on this machine: frames per second, forward + backward, per encoder, resolution and
numeric setting (fp32; ``channels_last: true``; bf16 autocast, as ``trainer.precision: bf16-mixed``), through ``ImageEncoder`` as training runs it.

    python benchmarks/encoder_throughput.py [--frames 64] [--repeats 3] [--threads N] [--sizes 76x76 120x160 ...]

Prints a Markdown table (and ``--out`` JSON). Which settings pay on a CPU decides the CPU configs' resolution
and whether channels-last / bf16 are worth turning on (issue vision-cpu).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]

from bench_scan import timed  # noqa: E402  (median seconds of repeated calls after a warm-up)
from mtil.nn.encoders import EncoderConfig, ImageEncoder  # noqa: E402

ENCODERS = {  # name -> EncoderConfig arguments
    "small_cnn + spatial softmax": {"image_backbone": "small_cnn", "pool": "spatial_softmax"},
    "small_cnn (4x4 grid)": {"image_backbone": "small_cnn"},
    "resnet18 GroupNorm + spatial softmax": {"image_backbone": "resnet18", "pool": "spatial_softmax"},
    "resnet18 frozen BN (ACT)": {"image_backbone": "resnet18", "norm": "frozen_bn"},
}
MODES = ("fp32", "channels_last", "bf16")


def step_fn(enc: ImageEncoder, frames: torch.Tensor, mode: str):
    params = [p for p in enc.parameters() if p.requires_grad]

    def run() -> None:
        for p in params:
            p.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
            out = enc(frames)
        out.float().square().mean().backward()

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=64, help="frames per forward+backward")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--sizes", nargs="+", default=["76x76", "120x160", "240x320", "480x640"])
    p.add_argument("--encoders", nargs="+", default=list(ENCODERS))
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"{args.frames} frames per call, median of {args.repeats}\n")
    print("| encoder | H×W | " + " | ".join(f"{m} frames/s" for m in args.modes) + " |")
    print("|---|---|" + "---|" * len(args.modes))
    for name in args.encoders:
        for size in args.sizes:
            h, w = (int(x) for x in size.split("x"))
            torch.manual_seed(0)
            frames = torch.randint(0, 256, (args.frames, 3, h, w), dtype=torch.uint8)
            cells, row = [], {"encoder": name, "size": size}
            for mode in args.modes:
                enc = ImageEncoder(EncoderConfig(**ENCODERS[name], image_features=64,
                                                 channels_last=mode == "channels_last")).train()
                t0 = time.monotonic()
                seconds = timed(step_fn(enc, frames, mode), args.repeats, "cpu")
                row[mode] = args.frames / seconds
                cells.append(f"{args.frames / seconds:.1f}")
                if time.monotonic() - t0 > 600:
                    print(f"(stopping {name} at {size}: over 10 minutes)")
                    break
            rows.append(row)
            print(f"| {name} | {h}×{w} | " + " | ".join(cells) + " |", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
