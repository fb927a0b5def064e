"""Read throughput: WebDataset shards vs the HDF5 source they were exported from.

    python benchmarks/shards.py --config conf/robomimic_square.yaml [--epochs 3] [--workers 0 2]

Exports the config's data with ``python -m mtil export-shards`` (timed) into a temporary directory, then
iterates whole training epochs of (a) the config's own data loader over its HDF5 files and (b) a
``ShardDataModule`` over the shards, each with 0 and N loader workers, and prints trajectories/s and MB/s
(bytes of the arrays delivered in the padded batches' valid steps). The page cache is warm for both (the
files are read once before timing).
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import torch

from mtil.batch import ACTION, LENGTH, OBS
from datamodules.shards import ShardDataModule
from mtil.cli import cli_main
from mtil.verbs.export_shards import main as export


def epoch(loader) -> tuple[int, int]:
    trajs = nbytes = 0
    for batch in loader:
        n = batch[LENGTH]
        trajs += n.numel()
        steps = int(n.sum())
        per_step = sum(v[0, 0].numel() * v.element_size() for v in batch[OBS].values()) + batch[ACTION][0, 0].numel() * 4
        nbytes += steps * per_step
    return trajs, nbytes


def timed(make_loader, epochs: int) -> tuple[float, float]:
    loader = make_loader()
    epoch(loader)  # warm the page cache and the workers' imports
    t0 = time.perf_counter()
    trajs = nbytes = 0
    for e in range(epochs):
        if hasattr(loader.sampler, "set_epoch"):
            loader.sampler.set_epoch(e + 1)
        t, b = epoch(loader)
        trajs, nbytes = trajs + t, nbytes + b
    dt = time.perf_counter() - t0
    return trajs / dt, nbytes / dt / 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", action="append", required=True)
    p.add_argument("--set", action="append", default=[], help="a data override (repeatable), e.g. --set=--data.init_args.path=FILE")
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--shard_size", type=int, default=16)
    args = p.parse_args()
    base = [a for c in args.config for a in ("--config", c)]
    argv = [*base, "--trainer.logger", "false", "--model.encoder.pretrained", "false", *args.set]
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "shards"
        dm = cli_main(argv, run=False).datamodule
        dm.prepare_data()
        t0 = time.perf_counter()
        index = export([*[a for c in args.config for a in ("--config", c)], "--out", str(out), "--shard-size", str(args.shard_size),
                        *[s for s in args.set if s.startswith("--data.")]])
        export_s = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in out.iterdir()) / 1e6
        n = sum(s["count"] for s in index["splits"]["train"])
        print(f"{' + '.join(args.config)}: {n} training trajectories; shards {size:.1f} MB, exported in {export_s:.1f} s; "
              f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread\n")
        print("| reader | loader workers | trajectories/s | MB/s |\n|---|---:|---:|---:|")
        for w in args.workers:
            def source(w=w):
                d = cli_main([*argv, f"--data.init_args.num_workers={w}"], run=False).datamodule
                d.prepare_data()
                d.setup("fit")
                return d.train_dataloader()

            def shards(w=w):
                d = ShardDataModule(str(out), batch_size=dm.batch_size, num_workers=w)
                d.setup("fit")
                return d.train_dataloader()

            for name, make in (("HDF5 source (" + type(dm).__name__ + ")", source), ("WebDataset shards", shards)):
                tps, mbs = timed(make, args.epochs)
                print(f"| {name} | {w} | {tps:.0f} | {mbs:.1f} |", flush=True)


if __name__ == "__main__":
    main()
