"""What a robosuite step with two 84x84 cameras costs on this machine, with MuJoCo's full rendering and with
``fast_render`` (no shadows, no reflections), the two interleaved round by round (issue vision-cpu).

    python benchmarks/render_cost.py [--tasks Lift PickPlaceCan] [--steps 20] [--rounds 3]

Each round times ``--steps`` steps of the scripted expert in each setting (physics and both cameras, as a
generation or a rollout runs them) after the same reset, and one frame of the agentview camera alone. Prints
the median per setting and the frames' mean absolute difference, to show what is left out.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from datamodules.generate import default_env_args, generated_keys  # noqa: E402
from mtil.envs.robosuite_env import RobosuiteEnv  # noqa: E402
from mtil.envs.robosuite_scripted import scripted_actions  # noqa: E402

def one_round(env: RobosuiteEnv, seed: int, steps: int) -> tuple[float, float, np.ndarray]:
    """Seconds per step (physics + cameras), seconds per agentview frame, and the first frame."""
    obs, _ = env.reset(seed=seed)
    acts = scripted_actions(env.raw)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(next(acts))
    per_step = (time.perf_counter() - t0) / steps
    t0 = time.perf_counter()
    env.sim.render(camera_name="agentview", height=84, width=84)
    return per_step, time.perf_counter() - t0, obs["agentview_image"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["Lift", "PickPlaceCan"])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    print("| task | rendering | ms per step (physics + 2 cameras) | ms per 84x84 frame | frame difference |")
    print("|---|---|---:|---:|---:|")
    for task in args.tasks:
        envs = {name: RobosuiteEnv(default_env_args(task, True, fast), generated_keys(True))
                for name, fast in (("full", False), ("fast_render", True))}
        steps: dict[str, list[float]] = {k: [] for k in envs}
        frames: dict[str, list[float]] = {k: [] for k in envs}
        first: dict[str, np.ndarray] = {}
        for r in range(args.rounds):
            for name, env in envs.items():
                s, f, img = one_round(env, r, args.steps)
                steps[name].append(s)
                frames[name].append(f)
                first[name] = img
        diff = float(np.abs(first["full"].astype(np.float32) - first["fast_render"].astype(np.float32)).mean())
        for name in envs:
            print(f"| {task} | {name} | {statistics.median(steps[name]) * 1e3:.1f} | "
                  f"{statistics.median(frames[name]) * 1e3:.1f} | {'' if name == 'full' else f'{diff:.1f} / 255'} |")
        for env in envs.values():
            env.close()


if __name__ == "__main__":
    main()
