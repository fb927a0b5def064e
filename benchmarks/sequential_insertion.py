"""The sequential-insertion task's demonstrations: how often the scripted generation succeeds, and how alike the
observations at the ends of the two ready-pose holds are (the ambiguity a Markovian policy cannot resolve).

For each seed it runs the scripted demonstration (end-effector rollout + joint replay, as
``python -m mtil generate act --task sim_sequential_insertion`` does), then compares the low-dimensional
observation (qpos + peg pose, 21 numbers) at the last step of the first hold with the one at the last step of the
second: the largest absolute entry difference, and the L2 distance after dividing each entry by its standard
deviation over all demonstrations (what a policy sees after normalisation). Both are set against the same
measures of the step-to-step change within the demonstrations and of the first hold's end across episodes.

    python benchmarks/sequential_insertion.py --seeds 50

The policies' comparison on this task is ``python benchmarks/compare.py --tasks act_sequential_lowdim``.
"""

from __future__ import annotations

import argparse
import collections
import platform
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=50, help="scripted attempts (seeds 0..N-1)")
    args = p.parse_args()

    from mtil.envs import aloha_sequential as seq
    from mtil.envs.aloha import AlohaEnv
    from mtil.envs.aloha_scripted import REPLAN_T, generate_demonstration, sample_holds

    ee, joint = AlohaEnv(seq.TASK, mode="ee"), AlohaEnv(seq.TASK)
    t0 = time.perf_counter()
    obs, ends, failures, first_steps = [], [], collections.Counter(), []
    for seed in range(args.seeds):
        d = generate_demonstration(seq.TASK, seed, cameras=(), ee_env=ee, joint_env=joint)
        if not d.success:
            failures[d.failure or "unknown"] += 1
            continue
        o = np.concatenate([d.qpos, d.env_state], 1)
        obs.append(o)
        h1, h2 = sample_holds(seed)
        end1 = REPLAN_T + h1 - 1
        ends.append((o[end1], o[end1 + 180 + h2]))  # the second hold ends 180 + h2 steps later
        first_steps.append([int(np.argmax(d.stage >= k)) for k in range(1, 5)])
    seconds = time.perf_counter() - t0
    ok = len(obs)
    print(f"sequential insertion demonstrations: {ok} of {args.seeds} scripted attempts succeeded "
          f"({ok / args.seeds:.0%}); {seconds / args.seeds:.2f} s per attempt; {platform.node()}")
    for reason, n in failures.most_common():
        print(f"  failed {n}x: {reason}")
    if not ok:
        raise SystemExit("no successful demonstration: nothing to measure")
    first = np.array(first_steps)
    print("step at which each stage is first reached (mean, min-max): " + "; ".join(
        f"stage {i + 1} {first[:, i].mean():.0f} ({first[:, i].min()}-{first[:, i].max()})" for i in range(4)))
    sd = np.concatenate(obs).std(0) + 1e-6
    hold_max = np.array([np.abs(a - b).max() for a, b in ends])
    hold_l2 = np.array([np.linalg.norm((a - b) / sd) for a, b in ends])
    step_max = np.concatenate([np.abs(np.diff(o, axis=0)).max(1) for o in obs])
    step_l2 = np.concatenate([np.linalg.norm(np.diff(o, axis=0) / sd, axis=1) for o in obs])
    across = [np.linalg.norm((ends[i][0] - ends[j][0]) / sd) for i in range(ok) for j in range(i)]
    print("\n| measure | end of hold 1 vs end of hold 2 (same episode) | step-to-step change (all steps) | "
          "end of hold 1, across episodes |")
    print("|---|---:|---:|---:|")
    print(f"| largest entry difference (rad or quaternion units): median / max | {np.median(hold_max):.4f} / "
          f"{hold_max.max():.4f} | {np.median(step_max):.4f} / — | — |")
    print(f"| normalised L2 distance: median / max | {np.median(hold_l2):.3f} / {hold_l2.max():.3f} | "
          f"{np.median(step_l2):.3f} / — | {np.median(across) if across else float('nan'):.3f} / — |")
    diff = np.stack([b - a for a, b in ends])  # hold 2 minus hold 1, per episode
    names = [f"qpos[{i}]" for i in range(14)] + ["peg x", "peg y", "peg z", "peg qw", "peg qx", "peg qy", "peg qz"]
    print(f"(the entry that differs most between the holds, normalised: {names[np.argmax(np.abs(diff).mean(0) / sd)]})")
    # A difference with the same sign in every episode is one a memoryless policy can learn to read; one whose sign
    # changes from episode to episode (e.g. where static friction stops a joint) tells it much less.
    print("\n| entry (hold 2 - hold 1) | median | median of abs | same sign as the median |")
    print("|---|---:|---:|---:|")
    for i in np.argsort(-np.median(np.abs(diff), 0))[:6]:
        med = np.median(diff[:, i])
        print(f"| {names[i]} | {med:+.4f} | {np.median(np.abs(diff[:, i])):.4f} | {np.mean(np.sign(diff[:, i]) == np.sign(med)):.0%} |")


if __name__ == "__main__":
    main()
