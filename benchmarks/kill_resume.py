"""Kill -9 at random moments of a fit, resume with ``--ckpt_path last``, and compare with an uninterrupted run.

The run: the memory task with dropout (0.1) and observation-noise augmentation (0.1), a loader worker,
validation and rollouts every epoch. One uninterrupted reference run, then ``--trials`` runs, each SIGKILLed
(by ``benchmarks/killpoints.py``) during a training epoch, a validation pass, the rollouts, or the write of
last.ckpt, half of them with ``TMPDIR`` on a tmpfs (``/dev/shm``), then resumed to the same number of epochs.
A trial passes when the resumed run's final weights, optimizer and scheduler states equal the reference's
bit for bit and its MLflow metric history, as a set of (key, step, value), equals the reference's (timing
metrics excepted) with no (key, step) logged twice.

``--signal SIGTERM`` sends a scheduler's SIGTERM at the same moments instead of SIGKILL: then the fit must stop
by itself with status 143, its MLflow run KILLED, and resume as exactly.

    python benchmarks/kill_resume.py [--trials 20] [--epochs 4] [--seed 0] [--workdir bench_kill] [--signal SIGKILL]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mtil.checkpoints import load_checkpoint  # noqa: E402
from mtil.tracking import is_timing  # noqa: E402

PHASES = ("train", "validation", "rollout", "checkpoint")


def fit_args(epochs: int, data_dir: str) -> list[str]:
    return [
        sys.executable, "-m", "mtil", "fit", "--config", str(REPO / "conf" / "memory.yaml"),
        "--trainer.max_epochs", str(epochs), "--trainer.enable_progress_bar", "false",
        "--trainer.enable_model_summary", "false", "--trainer.log_every_n_steps", "1",
        "--trainer.callbacks", json.dumps([
            {"class_path": "killpoints.KillAt"},
            {"class_path": "callbacks.rollout.RolloutCallback", "init_args": {"every_n_epochs": 1, "episodes": 6, "video": False}},
        ]),
        "--data.init_args.data_dir", data_dir, "--data.init_args.num_episodes", "24", "--data.init_args.batch_size", "4",
        "--data.init_args.delay", "4", "--data.init_args.num_workers", "1", "--data.init_args.augment_noise", "0.1",
        "--model.backbone.d_model", "32", "--model.backbone.d_state", "8", "--model.backbone.headdim", "8",
        "--model.backbone.dropout", "0.1", "--model.encoder.lowdim_hidden", "32",
    ]


def run(cmd: list[str], cwd: Path, env: dict[str, str], log: Path) -> int:
    with open(log, "ab") as f:
        return subprocess.run(cmd, cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT, timeout=900).returncode


def only_run(workdir: Path) -> tuple[Any, Any]:
    """(MLflow client, the one run) of a trial's or the reference's store."""
    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{workdir}/mlflow.db")
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    assert len(runs) == 1, f"{workdir}: {len(runs)} runs, expected 1"
    return client, runs[0]


def history(workdir: Path) -> tuple[set[tuple[str, int, float]], list[tuple[str, int]]]:
    """(set of (key, step, value) without timing metrics, (key, step) pairs logged more than once)."""
    client, run = only_run(workdir)
    rid = run.info.run_id
    triples, counts = set(), collections.Counter()
    for key in run.data.metrics:
        if is_timing(key):
            continue
        for m in client.get_metric_history(rid, key):
            triples.add((m.key, int(m.step), float(m.value)))
            counts[(m.key, int(m.step))] += 1
    return triples, sorted(k for k, n in counts.items() if n > 1)


def final_state(workdir: Path) -> dict[str, Any]:
    (last,) = list((workdir / "checkpoints" / "memory_cue").glob("*/last.ckpt"))
    ck = load_checkpoint(last)
    return {"state_dict": ck["state_dict"], "optimizer": ck["optimizer_states"], "scheduler": ck["lr_schedulers"],
            "global_step": ck["global_step"], "epoch": ck["epoch"]}


def same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    p.add_argument("--workdir", default="bench_kill")
    p.add_argument("--signal", default="SIGKILL", choices=("SIGKILL", "SIGTERM"),
                   help="SIGKILL: the process gets no say; SIGTERM: it stops itself, exits 143, the run KILLED")
    args = p.parse_args()
    expected_rc = -9 if args.signal == "SIGKILL" else 143
    root = Path(args.workdir).resolve()
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    data = root / "data"
    base_env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "benchmarks"), str(REPO), os.environ.get("PYTHONPATH", "")]),
                "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    base_env.pop("MLFLOW_TRACKING_URI", None)
    t0 = time.monotonic()
    ref = root / "reference"
    ref.mkdir()
    rc = run(fit_args(args.epochs, str(data)), ref, base_env, ref / "log.txt")
    if rc != 0:
        raise SystemExit(f"reference run failed (rc {rc}); see {ref / 'log.txt'}")
    ref_state, (ref_hist, ref_dups) = final_state(ref), history(ref)
    per_trial = time.monotonic() - t0
    print(f"reference: {args.epochs} epochs, {ref_state['global_step']} steps, {len(ref_hist)} metric values, "
          f"{per_trial:.0f} s; trials follow (ETA {2 * per_trial * args.trials / 60:.0f} min)", flush=True)
    rng = random.Random(args.seed)
    rows = []
    for i in range(args.trials):
        phase = PHASES[i % len(PHASES)]
        tmpfs = (i + i // len(PHASES)) % 2 == 1  # half the trials, alternating within each phase
        epoch = rng.randrange(1, args.epochs)  # after the first last.ckpt, so that `last` has something
        plan: dict[str, Any] = {"phase": phase, "epoch": epoch, "signal": args.signal}
        if phase == "train":
            plan["index"] = rng.randrange(0, 5)  # 5 training batches per epoch
        elif phase == "validation":
            plan["index"] = 0  # the validation split is one batch
        elif phase == "rollout":
            plan["delay_ms"] = rng.randrange(0, 150)
        else:
            plan["delay_us"] = rng.randrange(0, 400)
        work = root / f"trial{i:02d}"
        work.mkdir()
        env = dict(base_env)
        if tmpfs:
            tmp = Path("/dev/shm") / f"mtil_kill_{os.getpid()}_{i}"
            tmp.mkdir(parents=True, exist_ok=True)
            env["TMPDIR"] = str(tmp)
        killed = run(fit_args(args.epochs, str(data)), work, {**env, "MTIL_KILL_AT": json.dumps(plan)}, work / "log.txt")
        leftovers = [q.name for q in (work / "checkpoints").rglob(".*.tmp-*")]
        empty = [q.name for q in (work / "checkpoints").rglob("*.ckpt") if q.stat().st_size == 0]
        status = only_run(work)[1].info.status  # before the resume sets it RUNNING again
        after_last_step = "SIGTERM received after the fit's last step" in (work / "log.txt").read_text(errors="replace")
        resumed = run(fit_args(args.epochs, str(data)) + ["--ckpt_path", "last"], work, env, work / "log.txt")
        row = {"trial": i, "phase": phase, "epoch": epoch, "tmpfs": tmpfs, "plan": plan, "kill_rc": killed,
               "resume_rc": resumed, "status_after_kill": status, "after_last_step": after_last_step, "tmp_left_by_kill": leftovers, "empty_ckpts": empty}
        if resumed == 0:
            state, (hist, dups) = final_state(work), history(work)
            row.update(weights=same(state["state_dict"], ref_state["state_dict"]), optimizer=same(state["optimizer"], ref_state["optimizer"]),
                       scheduler=same(state["scheduler"], ref_state["scheduler"]), history=hist == ref_hist,
                       missing=len(ref_hist - hist), extra=len(hist - ref_hist), duplicates=len(dups))
        # a SIGKILLed run is marked at the next start; one SIGTERMed after its last step has finished
        stopped_right = args.signal == "SIGKILL" or status == ("FINISHED" if after_last_step else "KILLED")
        row["ok"] = bool(killed == expected_rc and stopped_right and resumed == 0 and row.get("weights") and row.get("optimizer") and row.get("scheduler")
                         and row.get("history") and not row.get("duplicates") and not empty)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if tmpfs:
            shutil.rmtree(env["TMPDIR"], ignore_errors=True)
    (root / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    print()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}; torch {torch.__version__}; "
          f"{time.monotonic() - t0:.0f} s in all")
    print()
    print(f"signal: {args.signal}")
    print(f"| phase stopped | trials | TMPDIR on tmpfs | exit status {expected_rc} | MLflow KILLED (FINISHED: after the last step) | resumed | "
          "weights+optimizer+scheduler identical | metric history identical | duplicates | pass |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for phase in PHASES:
        rs = [r for r in rows if r["phase"] == phase]
        if not rs:
            continue
        cnt = lambda f: sum(1 for r in rs if f(r))  # noqa: E731
        print(f"| {phase} | {len(rs)} | {cnt(lambda r: r['tmpfs'])} | {cnt(lambda r: r['kill_rc'] == expected_rc)} | "
              f"{cnt(lambda r: r['status_after_kill'] == 'KILLED')} ({cnt(lambda r: r['after_last_step'])}) | "
              f"{cnt(lambda r: r['resume_rc'] == 0)} | {cnt(lambda r: r.get('weights') and r.get('optimizer') and r.get('scheduler'))} | "
              f"{cnt(lambda r: r.get('history'))} | {sum(r.get('duplicates', 0) for r in rs)} | {cnt(lambda r: r['ok'])} |")
    ok = sum(r["ok"] for r in rows)
    print(f"\n{ok} / {len(rows)} trials resumed bit-identical with an identical metric history")
    if ok != len(rows):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
