"""Padding fraction of one training epoch with and without length bucketing.

    python benchmarks/padding.py --config conf/robomimic_square.yaml [--batch_size 16]

Builds the data module of a config (as ``fit`` would) and reports padded steps / all steps of its training
batches, plain shuffling vs bucketing.
"""

from __future__ import annotations

import argparse

from datamodules.sampling import TrajectoryBatchSampler, padding_fraction
from mtil.cli import cli_main


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", action="append", required=True)
    p.add_argument("--set", nargs="*", default=[], help="extra CLI overrides, e.g. --data.init_args.path=FILE")
    p.add_argument("--batch_size", type=int, default=16)
    args = p.parse_args()
    argv = [a for c in args.config for a in ("--config", c)] + ["--trainer.logger", "false", *args.set]
    dm = cli_main(argv, run=False).datamodule
    dm.prepare_data()
    dm.setup("fit")
    lengths = dm.train_set.lengths()
    print(f"{len(lengths)} training trajectories, lengths {min(lengths)}..{max(lengths)} (mean {sum(lengths) / len(lengths):.0f}); batch {args.batch_size}\n")
    print("| batching | padding fraction |\n|---|---:|")
    for name, lens in (("shuffled", None), ("length-bucketed (default)", lengths)):
        s = TrajectoryBatchSampler(len(lengths), args.batch_size, seed=0, lengths=lens)
        print(f"| {name} | {100 * padding_fraction(lengths, list(s)):.1f}% |")


if __name__ == "__main__":
    main()
