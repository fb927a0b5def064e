"""The scripted Square expert and variants of it: success over seeded attempts and the nut's tilt in the grasp.

The learned Square policy converts "nut over the peg" to success about as often as the scripted expert it
imitates (RESULTS.md §15b), and the expert's failures hang tilted in its handle grasp. This script runs the expert
(``mtil.envs.robosuite_scripted.square_phases``) with one change at a time and prints, per variant, the success
rate, the stage each failure missed and the nut's tilt (degrees from level) after the lift and at the release:

    python benchmarks/square_expert.py --seeds 0 40                           # the expert as it is
    python benchmarks/square_expert.py --seeds 0 40 --carry_gain 4            # slower carrying
    python benchmarks/square_expert.py --seeds 0 40 --level 1                 # roll/pitch feedback on the tilt
    python benchmarks/square_expert.py --seeds 0 40 --level 3 --closed_loop   # ... and the nut's centre steered

Each attempt is one robosuite episode (about 3 s on one core).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datamodules.generate import ROBOMIMIC_LOWDIM, default_env_args, failed_stage  # noqa: E402
from mtil.envs import robosuite_scripted as rs  # noqa: E402
from mtil.envs.robosuite_env import RobosuiteEnv  # noqa: E402

LIFT, SQUARE, RELEASE = 3, 4, 6  # indices into square_phases: lift, square the yaw, lower to the release height


def tilt(env: object, nut_id: int) -> tuple[float, np.ndarray]:
    """The nut's tilt from level in degrees, and its z axis in the world."""
    z = np.asarray(env.sim.data.body_xmat[nut_id]).reshape(3, 3)[:, 2]
    return float(np.degrees(np.arccos(np.clip(z[2], -1.0, 1.0)))), z


def variant_phases(env: object, closed_loop: bool) -> list[rs.Phase]:
    phases = rs.square_phases(env)
    if closed_loop:  # carry the nut's own centre over the peg, not the grasp offset measured once
        nut_id = env.obj_body_id[env.nuts[0].name]
        peg = np.asarray(env.sim.data.body_xpos[env.peg1_body_id]).copy()
        for i, height in ((RELEASE - 1, 0.25), (RELEASE, 0.12)):
            p = phases[i]

            def target(e: object, height: float = height) -> np.ndarray:
                eef = rs.eef_pos(e)
                return eef + np.r_[(peg - e.sim.data.body_xpos[nut_id])[:2], peg[2] + height - eef[2]]
            phases[i] = rs.Phase(target, p.gripper, p.tol, p.max_steps, p.min_steps, p.yaw)
    return phases


def attempt(env: RobosuiteEnv, seed: int, carry_gain: float, level: float, closed_loop: bool) -> dict:
    env.reset(seed=seed)
    e = env.raw
    nut_id = e.obj_body_id[e.nuts[0].name]
    phases = variant_phases(e, closed_loop)
    tilts, steps, info, done = {}, 0, {}, False
    for i, p in enumerate(phases):
        gain = carry_gain if SQUARE <= i <= RELEASE else 12.0
        for k in range(p.max_steps):
            a = rs.phase_action(e, p, k, gain)
            if a is None:
                break
            if level and LIFT <= i <= RELEASE:  # turn the gripper so that the nut's z axis comes up to the world's
                a[3:5] = np.clip(level * np.cross(tilt(e, nut_id)[1], [0.0, 0.0, 1.0])[:2], -1, 1)
            _, _, term, trunc, info = env.step(a)
            steps += 1
            if done := term or trunc:
                break
        tilts[i] = tilt(e, nut_id)[0]
        if done:
            break
    while not done and steps < env.horizon:  # hold still, gripper open, until the horizon
        a = np.zeros(e.action_dim)
        a[-1] = phases[-1].gripper
        _, _, term, trunc, info = env.step(a)
        steps += 1
        done = term or trunc
    success = bool(info.get("success"))
    return {"seed": seed, "success": success, "steps": steps, "tilt_lift": tilts.get(LIFT), "tilt_release": tilts.get(RELEASE),
            "failed_at": None if success else failed_stage("NutAssemblySquare", info.get("stage_success", [False]))}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs=2, default=[0, 40], metavar=("FIRST", "END"), help="attempt seeds FIRST..END-1")
    p.add_argument("--carry_gain", type=float, default=12.0, help="position gain while squaring and carrying (the expert: 12)")
    p.add_argument("--level", type=float, default=0.0, help="roll/pitch gain on the nut's tilt from the lift on (0: off)")
    p.add_argument("--closed_loop", action="store_true", help="steer the nut's centre over the peg")
    p.add_argument("--json", help="write every attempt here")
    args = p.parse_args(argv)
    env = RobosuiteEnv(default_env_args("NutAssemblySquare", False), list(ROBOMIMIC_LOWDIM))
    rows = []
    try:
        for s in range(*args.seeds):
            rows.append(attempt(env, s, args.carry_gain, args.level, args.closed_loop))
            print(json.dumps(rows[-1]), flush=True)
    finally:
        env.close()
    ok = [r for r in rows if r["success"]]
    mean = lambda xs: f"{np.mean(xs):.1f}" if xs else "-"  # noqa: E731
    failed: dict[str, int] = {}
    for r in rows:
        if r["failed_at"]:
            failed[r["failed_at"]] = failed.get(r["failed_at"], 0) + 1
    print("\n| variant | success | failures by the stage missed | tilt after lift: success / failure | tilt at release: success / failure |")
    print("|---|---:|---|---:|---:|")
    name = f"carry_gain {args.carry_gain:g}, level {args.level:g}" + (", closed loop" if args.closed_loop else "")
    bad = [r for r in rows if not r["success"]]
    print(f"| {name} | {len(ok)}/{len(rows)} | {json.dumps(failed)} | "
          f"{mean([r['tilt_lift'] for r in ok if r['tilt_lift'] is not None])} / {mean([r['tilt_lift'] for r in bad if r['tilt_lift'] is not None])} | "
          f"{mean([r['tilt_release'] for r in ok if r['tilt_release'] is not None])} / {mean([r['tilt_release'] for r in bad if r['tilt_release'] is not None])} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
