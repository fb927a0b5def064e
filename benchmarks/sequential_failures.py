"""Where a policy's sequential-insertion episodes went wrong: for each episode's first mistake (the stage
tracker's failure), the stage and where the peg's end lay relative to sockets A and B at that step.

It reruns ``python -m mtil evaluate`` on the checkpoint (the same episode seeds for the same ``--seed``) with the
tracker observed from outside, and prints one row per failed episode, grouped by failure, with the peg end's
offset from each socket's centre in cm (x: out of the sleeve's mouth, y: along the line of the sockets, which are
24 cm apart in y; z: up), plus the count of each failure and where they lay along y: at A, at B, or in between.
A failure named only when the episode ends (e.g. "the peg never went into socket A") is placed where the peg was
at the last step.
A memoryless policy that cannot tell which hold it is in averages the two approaches and ends up in between.

    python benchmarks/sequential_failures.py --ckpt_path checkpoints/.../epoch299-step001800.ckpt --episodes 50
"""

from __future__ import annotations

import argparse
import collections

import numpy as np


def where(rel_a: np.ndarray, rel_b: np.ndarray, inner: float) -> str:
    """"at A" / "at B" when the peg's end is in line with that sleeve (|y| within its inner half-width), else
    "between" (or "outside" beyond either socket in y)."""
    if abs(rel_a[1]) < inner:
        return "at A"
    if abs(rel_b[1]) < inner:
        return "at B"
    return "between" if rel_a[1] > 0 > rel_b[1] else "outside"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt_path", required=True, help="a checkpoint of a policy on act_sequential_lowdim")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="seed from which the episode seeds are drawn (as evaluate)")
    args = p.parse_args()

    from mtil.envs import aloha_sequential as seq
    from mtil.verbs import evaluate

    first: dict[int, tuple[str, int, np.ndarray, np.ndarray]] = {}  # the step of the first mistake
    last: dict[int, tuple[seq.StageTracker, np.ndarray, np.ndarray]] = {}  # every tracker's latest step
    update = seq.StageTracker.update

    def observed(tracker: seq.StageTracker, pairs: set, peg_pose: np.ndarray) -> int:
        before = tracker.failure
        stage = update(tracker, pairs, peg_pose)
        end = seq.peg_end(np.asarray(peg_pose))
        last[id(tracker)] = (tracker, end - seq.SOCKETS["a"], end - seq.SOCKETS["b"])
        if before is None and tracker.failure is not None:
            first[id(tracker)] = (tracker.failure, tracker.stage, *last[id(tracker)][1:])
        return stage

    seq.StageTracker.update = observed
    try:
        summary = evaluate.main(["--ckpt_path", args.ckpt_path, "--episodes", str(args.episodes),
                                 "--seed", str(args.seed), "--no_mlflow"])
    finally:
        seq.StageTracker.update = update

    def cm(v: np.ndarray) -> str:
        return "(" + ", ".join(f"{x * 100:+.1f}" for x in v) + ")"

    rows = [first.get(k) or (f"{t.reason()} (at the end)", t.stage, rel_a, rel_b)
            for k, (t, rel_a, rel_b) in last.items() if t.reason() is not None]
    rows.sort(key=lambda r: (r[0], r[3][1]))
    print(f"\n{len(rows)} of {summary['completed']} episodes failed (success {summary['success_rate']:.0%})")
    print("| first mistake | at stage | peg end - A (cm) | peg end - B (cm) | along y |\n|---|---:|---|---|---|")
    for failure, stage, rel_a, rel_b in rows:
        print(f"| {failure} | {stage} | {cm(rel_a)} | {cm(rel_b)} | {where(rel_a, rel_b, seq.SLEEVE_INNER)} |")
    counts = collections.Counter((r[0], where(r[2], r[3], seq.SLEEVE_INNER)) for r in rows)
    print("\n| first mistake | along y | episodes |\n|---|---|---:|")
    for (failure, place), n in sorted(counts.items()):
        print(f"| {failure} | {place} | {n} |")
    print(f"\nall failures named at the end (evaluate's count): {summary['failures']}")


if __name__ == "__main__":
    main()
