"""``python -m mtil runs``: the fits under a checkpoint root, newest first, with what a resume needs.

    name                          run id    status    epoch  best val/loss  started           directory
    memory-20261213-171500-3fa2   5f0c1a2b  FINISHED     80  0.0123 (67)    2026-12-13 17:15  checkpoints/memory_cue/5f0c...

A run that MLflow still shows RUNNING while the process that ran it on this host is gone (kill -9, power loss) is
set KILLED here, ending when its directory was last written; ``--ckpt_path <run id>`` resumes it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from mtil.checkpoints import load_checkpoint, mark_dead_runs_killed, read_marker, run_dirs, run_started
from mtil.tracking import resolve_tracking_uri


def describe(run_dir: Path) -> dict[str, Any]:
    marker = read_marker(run_dir)
    row: dict[str, Any] = {"name": marker.get("run_name") or "-", "run_id": marker.get("run_id") or run_dir.name,
                           "dir": str(run_dir), "started": run_started(run_dir), "status": "-", "epoch": "-", "best": "-"}
    last = run_dir / "last.ckpt"
    if last.is_file():
        try:
            row["epoch"] = int(load_checkpoint(last).get("epoch", -1)) + 1  # epochs done
        except ValueError as e:
            row["epoch"] = f"unreadable ({e})"[:40]
    else:
        row["epoch"] = "no last.ckpt"
    if marker.get("run_id"):
        try:
            import mlflow

            run = mlflow.MlflowClient(resolve_tracking_uri(marker.get("tracking_uri"))).get_run(marker["run_id"])
            row["status"] = run.info.status
            tags = run.data.tags
            if tags.get("best_val_loss"):
                row["best"] = f"{tags['best_val_loss']} ({tags.get('best_epoch', '?')})"
        except Exception as e:  # noqa: BLE001 - a store that is gone still leaves the local facts worth listing
            row["status"] = f"? ({type(e).__name__})"
    return row


def table(rows: list[dict[str, Any]]) -> str:
    head = ["name", "run id", "status", "epoch", "best val/loss (epoch)", "started", "directory"]
    body = [[r["name"], r["run_id"][:8], r["status"], str(r["epoch"]), r["best"],
             time.strftime("%Y-%m-%d %H:%M", time.localtime(r["started"])) if r["started"] > 0 else "-", r["dir"]]
            for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(line, widths)).rstrip() for line in [head, *body])


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(prog="python -m mtil runs", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint_root", default="checkpoints",
                        help="where fits write (checkpoint.root_dir, or a folder above it); default ./checkpoints")
    parser.add_argument("--limit", type=int, default=20, help="the newest N runs (0: all)")
    args = parser.parse_args(argv)
    root = Path(args.checkpoint_root)
    if not root.is_dir():
        raise SystemExit(f"error: --checkpoint_root {root}: no such directory (fits write under checkpoint.root_dir)")
    killed = mark_dead_runs_killed(root)
    dirs = sorted(run_dirs(root), key=run_started, reverse=True)
    rows = [describe(d) for d in (dirs[: args.limit] if args.limit else dirs)]
    if not rows:
        print(f"no runs under {root}")
        return rows
    print(table(rows))
    if killed:
        print(f"set KILLED (their process is gone): {', '.join(killed)}; resume one with --ckpt_path <run id>")
    return rows
