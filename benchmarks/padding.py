"""Padding fraction of one training epoch, with and without length bucketing, through the real data loaders.

    python benchmarks/padding.py --config conf/robomimic_square.yaml [--set=--data.init_args.batch_size=16]
    python benchmarks/padding.py --config conf/robomimic_square.yaml --set=--data=datamodules.shards.ShardDataModule \
        --set=--data.init_args.path=SHARD_DIR   # the streaming reader

Builds the config's data module (as ``fit`` would) twice, ``bucket`` off and on, iterates one epoch of its
training loader and reports padded steps / all steps (what ``train/padding_fraction`` logs).
"""

from __future__ import annotations

import argparse
import platform

from mtil.batch import MASK
from mtil.cli import cli_main


def epoch_padding(argv: list[str], bucket: bool) -> tuple[float, int, list[int]]:
    dm = cli_main([*argv, f"--data.init_args.bucket={str(bucket).lower()}"], run=False).datamodule
    dm.prepare_data()
    dm.setup("fit")
    valid = total = batches = 0
    lengths: list[int] = []
    for batch in dm.train_dataloader():
        mask = batch[MASK]
        valid, total, batches = valid + int(mask.sum()), total + mask.numel(), batches + 1
        lengths += mask.sum(1).tolist()
    return 1 - valid / total, batches, lengths


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", action="append", required=True)
    p.add_argument("--set", action="append", default=[], help="an extra CLI override (repeatable), e.g. --set=--data.init_args.path=FILE")
    args = p.parse_args()
    argv = [a for c in args.config for a in ("--config", c)] + ["--trainer.logger", "false", "--model.encoder.pretrained", "false", *args.set]
    rows = [(bucket, *epoch_padding(argv, bucket)) for bucket in (False, True)]
    lengths = rows[0][3]
    print(f"{' + '.join(args.config)} {' '.join(args.set)}: {len(lengths)} training trajectories, lengths "
          f"{min(lengths)}..{max(lengths)} (mean {sum(lengths) / len(lengths):.0f}); {platform.processor() or platform.machine()}\n")
    print("| batching | batches | padding fraction |\n|---|---:|---:|")
    for bucket, frac, batches, _ in rows:
        print(f"| {'length-bucketed (default)' if bucket else 'shuffled'} | {batches} | {100 * frac:.1f}% |")


if __name__ == "__main__":
    main()
