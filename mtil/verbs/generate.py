"""``python -m mtil generate``: scripted demonstrations written in the dataset layouts users already have.

    python -m mtil generate act --task sim_transfer_cube --episodes 50 --out data/act/sim_transfer_cube
    python -m mtil generate act --task sim_sequential_insertion --episodes 50 --cameras --out data/act/sim_sequential_insertion_lowdim
    python -m mtil generate robomimic --task Lift --episodes 200 --out data/robomimic/lift/low_dim.hdf5
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def build_parser() -> argparse.ArgumentParser:
    from mtil.envs.aloha import TASKS as ALOHA_TASKS  # no simulator is imported with it

    p = argparse.ArgumentParser(prog="python -m mtil generate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="benchmark", required=True)
    act = sub.add_parser("act", help="the simulated ALOHA tasks (ACT's two and the paper's sequential insertion), in ACT's "
                                     "episode_{i}.hdf5 layout")
    act.add_argument("--task", choices=list(ALOHA_TASKS), required=True)
    act.add_argument("--episodes", type=int, default=50, help="successful episodes wanted in --out")
    act.add_argument("--out", required=True, help="directory; a re-run continues after the episodes already there")
    act.add_argument("--cameras", nargs="*", default=["top"], help="cameras to render (none for low-dim only)")
    act.add_argument("--height", type=int, default=480)
    act.add_argument("--width", type=int, default=640)
    act.add_argument("--roi", type=int, nargs=4, metavar=("TOP", "LEFT", "H", "W"), default=None,
                     help="store only this region of each --height x --width frame (e.g. the table under the top "
                          "camera); train and roll out with data.init_args.gen_roi set to the same")
    act.add_argument("--compression", choices=["gzip", "lzf", "none"], default="gzip",
                     help="HDF5 compression of the image datasets (default gzip: h5py, and so ACT's loader, reads it "
                          "as it is; none: as ACT's record_sim_episodes.py writes them)")
    act.add_argument("--no_env_state", action="store_true", help="leave out /observations/env_state")
    act.add_argument("--seed", type=int, default=0, help="seed of the first episode's object pose")
    act.add_argument("--fast_render", action="store_true",
                     help="cheaper frames (no shadows, no multisampling) instead of ACT's rendering; train and roll out "
                          "with data.init_args.fast_render: true then")
    rm = sub.add_parser("robomimic", help="robosuite tasks with scripted OSC policies, in the Robomimic HDF5 layout")
    rm.add_argument("--task", choices=["Lift", "PickPlaceCan", "NutAssemblySquare"], required=True)
    rm.add_argument("--episodes", type=int, default=200, help="successful demonstrations to write")
    rm.add_argument("--out", required=True, help="the HDF5 file (written atomically)")
    rm.add_argument("--images", action="store_true", help="also store agentview and eye-in-hand 84x84 images")
    rm.add_argument("--seed", type=int, default=0)
    rm.add_argument("--action_noise", type=float, default=0.0,
                    help="DART-style collection: Gaussian noise of this std on the executed position and yaw actions, "
                         "the scripted (corrective) action recorded as the label")
    rm.add_argument("--noisy_finish", action="store_true",
                    help="keep the noise on after the last stage before success (default: the final placement is clean)")
    rm.add_argument("--fast_render", action="store_true",
                    help="camera frames without shadows and reflections (a step 2.2x cheaper on a CPU here); kept in "
                         "the file's env_args, so rollouts from it render the same")
    rm.add_argument("--workers", type=int, default=1,
                    help="simulate the attempts in this many processes (the same file as with one)")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.benchmark == "act":
        from datamodules.generate import generate_act_episodes

        stats = generate_act_episodes(args.task, args.episodes, args.out, args.cameras, args.height, args.width,
                                      None if args.compression == "none" else args.compression, env_state=not args.no_env_state, seed=args.seed,
                                      fast_render=args.fast_render, roi=args.roi)
        print(json.dumps(stats, indent=1))
        return stats
    if args.benchmark == "robomimic":
        from datamodules.generate import generate_robomimic

        stats = generate_robomimic(args.task, args.episodes, args.out, images=args.images, seed=args.seed,
                                   action_noise=args.action_noise, clean_finish=not args.noisy_finish,
                                   fast_render=args.fast_render, workers=args.workers)
        print(json.dumps(stats, indent=1))
        return stats
    raise SystemExit(f"unknown benchmark {args.benchmark!r}")
