"""LIBERO rollouts for real: seconds per episode of one LIBERO task in the LIBERO simulator, run through the
worker protocol in LIBERO's own interpreter, with the success the policy reaches.

    python benchmarks/libero_rollout.py --python /path/to/libero-venv/bin/python [--suite libero_10]
        [--task KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it] [--episodes 2] [--ckpt_path CKPT]

Without ``--ckpt_path`` the policy is an untrained MTIL policy of conf/libero_long.yaml's shape (these machines
cannot download LIBERO's demonstrations), so the success is a floor and the timing is the point.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from datamodules.libero import LiberoDataModule

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from libero_files import write_libero_file  # noqa: E402 - the tests' small LIBERO-layout files
from mtil.module import MTILModule
from mtil.nn.backbone import BackboneConfig
from mtil.nn.encoders import EncoderConfig
from mtil.rollout import episode_seeds, run_episodes, summarize


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--python", default=os.environ.get("MTIL_LIBERO_PYTHON"), help="interpreter that has LIBERO")
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--task", default="KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it")
    p.add_argument("--episodes", type=int, default=2, help="run concurrently, one worker process each")
    p.add_argument("--max_steps", type=int, default=None, help="default: LIBERO's 600")
    p.add_argument("--ckpt_path")
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        # a one-demo file in LIBERO's layout names the task; the data module builds its environment factory
        path = write_libero_file(Path(tmp) / args.suite / f"{args.task}_demo.hdf5", args.task, demos=1, suite=args.suite)
        dm = LiberoDataModule(str(path), python=args.python, task_embedding="none")
        if args.ckpt_path:
            policy = MTILModule.load_from_checkpoint(args.ckpt_path, map_location="cpu").policy
        else:
            module = MTILModule(dm.obs_spec, dm.action_dim, chunk_size=16,
                                backbone=BackboneConfig(d_model=256, n_layers=4, d_state=64, headdim=64),
                                encoder=EncoderConfig(image_backbone="resnet18", image_features=128))
            dm.setup("fit")
            module.policy.normalizer.set_stats(dm.stats)
            policy = module.policy
        t0 = time.perf_counter()
        results, _ = run_episodes(policy, dm.env_factory(), episode_seeds(0, args.episodes), max_steps=args.max_steps)
        wall = time.perf_counter() - t0
    s = summarize(results)
    steps = sum(r.length for r in results)
    print(f"{args.suite}/{args.task}, {args.episodes} episodes in parallel worker processes ({args.python}); "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs\n")
    print("| policy | episodes | success | steps | wall time (s) | s / episode | s / step (all episodes) | errors |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {'checkpoint' if args.ckpt_path else 'untrained MTIL (ResNet-18, 4-layer Mamba-2)'} | {args.episodes} | "
          f"{s['success_rate']:.0%} | {steps} | {wall:.1f} | {wall / args.episodes:.1f} | {wall / max(steps, 1) * args.episodes:.3f} | {s['errors']} |")
    if s["errors"]:
        print(s.get("error_messages"))


if __name__ == "__main__":
    main()
