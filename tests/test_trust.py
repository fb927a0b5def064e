"""Trustworthy runs: atomic checkpoints, checkpoints that cannot run code, `last` that is the last run, resume
that changes nothing it should not, and failures recorded as failures. Real processes where it matters."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, mlflow_client, tiny_fit_args
from mtil.checkpoints import load_checkpoint
from mtil.files import append_line, atomic_write_bytes
from mtil.cli import cli_main, main

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def runs(client):
    return client.search_runs([e.experiment_id for e in client.search_experiments()])


def mtil(args: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    """``python -m mtil ARGS`` as a user runs it, with the kill instrument importable."""
    full = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "benchmarks"), str(REPO)]), **(env or {})}
    full.pop("MLFLOW_TRACKING_URI", None)
    # SIGINT back to its default: a pytest-xdist worker ignores it, the child would inherit that, and Python then
    # never raises KeyboardInterrupt (what Ctrl-C in a terminal gives the fit)
    return subprocess.run([sys.executable, "-m", "mtil", *args], cwd=cwd, env=full, capture_output=True, text=True,
                          timeout=timeout, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


KILLER = ["--trainer.callbacks+=killpoints.KillAt"]


# ------------------------------------------------------------------------------------------ 1. atomic writes
def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "last.ckpt"
    target.write_bytes(b"old")

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        atomic_write_bytes(target, b"new" * 1000)
    monkeypatch.undo()
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]
    # a read-only filesystem (EROFS when the temporary is created; root ignores directory modes, so it is raised)
    import builtins

    real_open = builtins.open

    def read_only(file, mode="r", *args, **kwargs):
        if "w" in mode and ".tmp-" in str(file):
            raise OSError(errno.EROFS, "Read-only file system", str(file))
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", read_only)
    with pytest.raises(OSError, match="Read-only file system"):
        atomic_write_bytes(target, b"new")
    monkeypatch.undo()
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]


def test_appended_line_is_all_or_nothing(tmp_path, monkeypatch):
    """A benchmark's ``runs.jsonl`` grows a line at a time: a failed write leaves the lines before it, and a file
    whose last line lost its newline gets one before the next line (never two runs on one line)."""
    log = tmp_path / "runs.jsonl"
    append_line(log, '{"seed": 100}')
    append_line(log, '{"seed": 200}\n')
    assert log.read_text() == '{"seed": 100}\n{"seed": 200}\n'

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        append_line(log, '{"seed": 300}')
    monkeypatch.undo()
    assert log.read_text() == '{"seed": 100}\n{"seed": 200}\n' and [p.name for p in tmp_path.iterdir()] == ["runs.jsonl"]
    log.write_text('{"seed": 100}')  # written by hand, or by an older version, without the final newline
    append_line(log, '{"seed": 300}')
    assert log.read_text().splitlines() == ['{"seed": 100}', '{"seed": 300}']


def test_kill_during_the_checkpoint_write_with_tmpdir_on_tmpfs_resumes(workdir):
    """SIGKILL while last.ckpt is being written, TMPDIR on a tmpfs: the previous last.ckpt is whole, the
    interrupted temporary is cleaned up on resume, and the resumed run finishes."""
    shm = Path("/dev/shm")
    tmp = shm / f"mtil_test_{os.getpid()}" if shm.is_dir() else workdir / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    env = {"TMPDIR": str(tmp)}
    args = tiny_fit_args(epochs=3)
    try:
        killed = mtil(args + KILLER, workdir, {**env, "MTIL_KILL_AT": json.dumps({"phase": "checkpoint", "epoch": 1})})
        assert killed.returncode == -9, killed.stderr[-2000:]
        (run_dir,) = (workdir / "checkpoints" / "memory_cue").iterdir()
        assert list(run_dir.glob(".last.ckpt.tmp-*")), "the kill did not land in the write"
        ckpt = load_checkpoint(run_dir / "last.ckpt")  # whole: the previous epoch's
        assert ckpt["epoch"] == 0
        resumed = mtil(args + ["--ckpt_path", "last"], workdir, env)
        assert resumed.returncode == 0, resumed.stderr[-2000:]
        assert not list(run_dir.glob(".*.tmp-*"))
        assert load_checkpoint(run_dir / "last.ckpt")["epoch"] == 2
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def test_last_is_written_every_epoch_and_at_the_end(workdir):
    """Validation every 5 epochs, 3 epochs: last.ckpt still holds the end of epoch 3 (not a validation's state)."""
    cli_main(tiny_fit_args(epochs=3, extra=["--trainer.check_val_every_n_epoch", "5"]))
    (last,) = (workdir / "checkpoints" / "memory_cue").glob("*/last.ckpt")
    ckpt = load_checkpoint(last)
    assert ckpt["epoch"] == 2 and ckpt["global_step"] == 9  # 3 epochs x 3 batches
    cli_main(tiny_fit_args(epochs=2, extra=["--trainer.max_steps", "4", "--checkpoint.root_dir", "ck_steps"]))
    (last,) = (workdir / "ck_steps").glob("*/last.ckpt")
    assert load_checkpoint(last)["global_step"] == 4  # stopped inside epoch 2: written at fit end



def test_sigterm_stops_the_fit_killed_exits_143_and_resumes(workdir):
    """A scheduler's SIGTERM inside epoch 1: the fit stops after that batch, exits 143 (not Lightning's 0), says
    what last.ckpt holds, and MLflow shows the run KILLED; the same command with --ckpt_path last finishes it.
    A SIGTERM after the last training step leaves a finished fit, and still stops the caller; Ctrl-C exits 1, KILLED."""
    args = tiny_fit_args(epochs=3)
    plan = {"phase": "train", "epoch": 1, "index": 0, "signal": "SIGTERM"}
    stopped = mtil(args + KILLER, workdir, {"MTIL_KILL_AT": json.dumps(plan)})
    assert stopped.returncode == 143, stopped.stderr[-2000:]
    (run_dir,) = (workdir / "checkpoints" / "memory_cue").iterdir()
    assert re.search(r"stopped by SIGTERM in epoch 1 \(step 4\): \S+last\.ckpt holds the end of epoch 0 \(step 3\); "
                     r"the same command with --ckpt_path last goes on", stopped.stderr), stopped.stderr[-2000:]
    assert load_checkpoint(run_dir / "last.ckpt")["epoch"] == 0
    client = mlflow_client()
    (run,) = runs(client)
    assert run.info.status == "KILLED"
    resumed = mtil(args + ["--ckpt_path", "last"], workdir)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert load_checkpoint(run_dir / "last.ckpt")["global_step"] == 9
    assert client.get_run(run.info.run_id).info.status == "FINISHED"
    assert len(client.get_metric_history(run.info.run_id, "val/loss")) == 3
    late = mtil(tiny_fit_args(epochs=1, extra=["--checkpoint.root_dir", "ck_late"]) + KILLER, workdir,
                {"MTIL_KILL_AT": json.dumps({"phase": "train_end", "signal": "SIGTERM"})})
    assert late.returncode == 143 and "SIGTERM received after the fit's last step: the fit finished" in late.stderr
    (late_run,) = [r for r in runs(client) if r.info.run_id != run.info.run_id]
    assert late_run.info.status == "FINISHED"
    assert load_checkpoint(next((workdir / "ck_late").glob("*/last.ckpt")))["global_step"] == 3
    interrupted = mtil(tiny_fit_args(epochs=3, extra=["--checkpoint.root_dir", "ck_int"]) + KILLER, workdir,
                       {"MTIL_KILL_AT": json.dumps({**plan, "signal": "SIGINT"})})  # Ctrl-C
    assert interrupted.returncode == 1 and "stopped by Ctrl-C in epoch 1 (step 4)" in interrupted.stderr
    (int_run,) = [r for r in runs(client) if r.info.run_id not in (run.info.run_id, late_run.info.run_id)]
    assert int_run.info.status == "KILLED"

# ---------------------------------------------------------------------------------------- 2. safe loading
class Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def crafted_checkpoint(path: Path, marker: Path) -> Path:
    torch.save({"state_dict": {}, "hyper_parameters": {"x": Payload(marker)}, "epoch": 0, "global_step": 0}, path)
    return path


def test_crafted_checkpoint_never_runs_its_payload(workdir):
    """fit (as a user runs it, in its own process), validate and evaluate (in this one, where the payload's class
    is importable, so an unsafe load would surely run it) refuse the file, as does evaluate fetching it by run id."""
    marker = workdir / "PWNED"
    bad = crafted_checkpoint(workdir / "evil.ckpt", marker)
    done = mtil(["fit", *tiny_fit_args()[1:], "--ckpt_path", str(bad)], workdir)
    assert done.returncode != 0 and f"{bad}: refused: loading it would run code" in done.stderr, done.stderr[-1500:]
    for argv in (["validate", *tiny_fit_args()[1:], "--ckpt_path", str(bad)],
                 ["evaluate", "--ckpt_path", str(bad), "--episodes", "1", "--no_mlflow"]):
        with pytest.raises(ValueError, match=f"{re.escape(str(bad))}: refused: loading it would run code"):
            main(argv)
    # planted as a run's artifact in the tracking store and fetched by run id
    import mlflow

    client = mlflow_client()
    exp = client.create_experiment("planted")
    rid = client.create_run(exp).info.run_id
    staged = workdir / "stage" / "last.ckpt"
    staged.parent.mkdir()
    shutil.copy(bad, staged)
    from mtil.tracking import checkpoint_artifact_dir

    client.log_artifact(rid, str(staged), checkpoint_artifact_dir("last.ckpt"))  # where fit's logger puts it
    with pytest.raises(ValueError, match=": refused: loading it would run code"):
        main(["evaluate", "--ckpt_path", rid, "--episodes", "1", "--no_mlflow"])
    assert not (workdir / "checkpoints" / rid / "last.ckpt").exists()  # not kept where a resume would take it
    assert not marker.exists()
    assert mlflow.__version__  # the store was really used


def test_old_checkpoints_with_pickled_configs_still_load(workdir):
    from mtil.nn.backbone import BackboneConfig

    path = workdir / "old.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"backbone": BackboneConfig(d_model=8)}}, path)
    assert load_checkpoint(path)["hyper_parameters"]["backbone"].d_model == 8


# ------------------------------------------------------------------------------------------------ 3. last
def test_last_refuses_a_newer_run_without_checkpoint_and_continues_a_finished_one(workdir):
    cli_main(tiny_fit_args(epochs=2))
    (older,) = runs(mlflow_client())
    killed = mtil(tiny_fit_args(epochs=2) + KILLER, workdir, {"MTIL_KILL_AT": json.dumps({"phase": "train", "epoch": 0})})
    assert killed.returncode == -9
    before = {p: p.stat().st_mtime_ns for p in (workdir / "checkpoints").rglob("*.ckpt")}
    with pytest.raises(FileNotFoundError, match=rf"newest run .* was stopped before writing its first checkpoint.*--ckpt_path {older.info.run_id}"):
        cli_main(tiny_fit_args(epochs=3, extra=["--ckpt_path", "last"]))
    assert {p: p.stat().st_mtime_ns for p in (workdir / "checkpoints").rglob("*.ckpt")} == before
    client = mlflow_client()
    assert client.get_run(older.info.run_id).info.status == "FINISHED"
    (newer,) = [r for r in runs(client) if r.info.run_id != older.info.run_id]
    assert newer.info.status == "KILLED"  # no longer RUNNING forever
    # the older, finished run continues to more epochs when named, and says so
    done = mtil(tiny_fit_args(epochs=3) + ["--ckpt_path", older.info.run_id], workdir)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming MLflow run {older.info.run_id}" in done.stdout + done.stderr
    assert len(client.get_metric_history(older.info.run_id, "val/loss")) == 3


# ---------------------------------------------------------------------------------- 6. changed parameters
def test_resume_with_a_changed_parameter_records_it_and_keeps_the_run(workdir):
    cli_main(tiny_fit_args(epochs=2))
    client = mlflow_client()
    (run,) = runs(client)
    rid = run.info.run_id
    cli_main(tiny_fit_args(epochs=3, extra=["--ckpt_path", "last", "--model.lr", "0.0005"]))
    after = client.get_run(rid)
    assert after.info.status == "FINISHED" and after.data.params["model.lr"] == run.data.params["model.lr"]
    assert json.loads(after.data.tags["mtil.resume_changed_params"])["lr"] == ["0.002", "0.0005"]
    # a resume that fails (bad data) leaves the finished run FINISHED
    bad = workdir / "bad_data"
    shutil.copytree(workdir / "data" / "cue", bad)
    import h5py

    with h5py.File(sorted(bad.glob("episode_*.hdf5"))[0], "a") as f:
        f["action"][0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        cli_main(tiny_fit_args(data_dir=str(bad), epochs=4, extra=["--ckpt_path", "last"]))
    after = client.get_run(rid)
    assert after.info.status == "FINISHED" and "mtil.resume_failed" in after.data.tags
    # an incompatible model is refused before anything is touched
    with pytest.raises(ValueError, match="made for another model"):
        cli_main(tiny_fit_args(epochs=4, extra=["--ckpt_path", "last", "--model.backbone.d_model", "32"]))
    assert client.get_run(rid).info.status == "FINISHED"


def test_checkpoint_from_another_store_resumes_as_a_new_tagged_run(workdir, tmp_path_factory, monkeypatch):
    cli_main(tiny_fit_args(epochs=2))
    (src,) = runs(mlflow_client())
    (ckpt,) = (workdir / "checkpoints" / "memory_cue").glob("*/last.ckpt")
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    shutil.copy(ckpt, elsewhere / "copied.ckpt")
    os.symlink(workdir / "data", elsewhere / "data")
    monkeypatch.chdir(elsewhere)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # MLflow exports the first store's URI in-process
    cli_main(tiny_fit_args(epochs=3, extra=["--ckpt_path", "copied.ckpt"]))
    (new,) = runs(mlflow_client())
    assert new.info.run_id != src.info.run_id and new.info.status == "FINISHED"
    assert new.data.tags["mtil.resumed_from"].endswith(f"#{src.info.run_id}")
    assert len(mlflow_client().get_metric_history(new.info.run_id, "val/loss")) == 1  # only the resumed epoch


# ------------------------------------------------------------------------------------- 7. failures as such
def test_fit_stops_before_training_when_the_rollout_env_cannot_start(workdir):
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"rollout environment cannot start .*no reset today.*trainer.callbacks"):
        cli_main(tiny_fit_args(extra=["--trainer.callbacks.env_factory", "test_trust.broken_env"]))
    assert time.monotonic() - t0 < 30
    assert not list(workdir.glob("checkpoints/**/*.ckpt"))


def broken_env(render_mode=None):
    return BrokenEnv()


class BrokenEnv:
    """An environment whose simulator cannot start."""

    def __init__(self, render_mode=None) -> None:
        pass

    def reset(self, **kw):
        raise OSError("no reset today")

    def close(self) -> None:
        pass


def test_rollout_round_with_errors_logs_no_success_from_them(workdir):
    from functools import partial

    from callbacks.rollout import RolloutCallback
    from test_rollout import CrashingEnv

    cli_main(tiny_fit_args(epochs=1))
    client = mlflow_client()
    (run,) = runs(client)

    class Logger:
        def __init__(self) -> None:
            self.logged: dict[str, float] = {}

        def log_metrics(self, metrics, step):
            self.logged.update(metrics)

    class Trainer:
        loggers = [Logger()]
        global_step = 0
        datamodule = None
        current_epoch = 0

    from mtil.module import MTILModule

    (last,) = (workdir / "checkpoints" / "memory_cue").glob("*/last.ckpt")
    module = MTILModule.load_from_checkpoint(last, weights_only=True)
    cb = RolloutCallback(episodes=2, video=False, env_factory=partial(CrashingEnv, "cue", delay=4))
    summary = cb.evaluate(Trainer(), module)
    logged = Trainer.loggers[0].logged
    assert summary["errors"] == 2 and logged["rollout/errors"] == 2 and logged["rollout/completed"] == 0
    assert "rollout/success_rate" not in logged and "rollout/mean_return" not in logged
    assert run.info.status == "FINISHED"


def test_evaluate_exits_non_zero_with_the_first_error(workdir):
    cli_main(tiny_fit_args(epochs=1))
    # every episode overruns the evaluation's deadline: errors, not failures of the policy
    done = mtil(["evaluate", "--ckpt_path", "last", "--checkpoint_root", "checkpoints/memory_cue", "--episodes", "2",
                 "--timeout_s", "1e-9", "--output", "eval.json"], workdir)
    assert done.returncode != 0
    assert "2 of 2 episodes errored" in done.stderr and "the first: timeout" in done.stderr, done.stderr[-1500:]
    assert "no result: all 2 episodes errored" in done.stdout and "success" not in done.stdout
    assert json.loads((workdir / "eval.json").read_text())["success_rate"] is None
    (ev,) = [r for r in runs(mlflow_client()) if r.data.tags.get("mtil.kind") == "evaluate"]
    assert ev.info.status == "FAILED" and "eval/success_rate" not in ev.data.metrics and ev.data.metrics["eval/errors"] == 2


def test_lifelong_never_computes_metrics_from_errored_evaluations():
    from functools import partial

    from mtil.lifelong.config import LifelongConfig
    from mtil.lifelong.protocol import evaluate_task
    from test_rollout import CrashingEnv, tiny_policy

    class DM:
        def env_factory(self, task):
            return partial(CrashingEnv, "cue", delay=4)

    with pytest.raises(RuntimeError, match="2 of 2 evaluation episodes errored"):
        evaluate_task(tiny_policy(), DM(), 0, LifelongConfig(episodes=2))


# -------------------------------------------------------------------------------------------- 8. bad data
def test_nan_validation_loss_stops_the_run():
    from mtil.module import MTILModule

    module = MTILModule({"state": [3]}, 2, chunk_size=2, backbone={"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8})
    module.val_loss.update(torch.tensor(float("nan")), weight=1)
    module.val_mse.update(torch.zeros(1, 2), torch.zeros(1, 2))
    module.val_mae.update(torch.zeros(1, 2), torch.zeros(1, 2))
    with pytest.raises(FloatingPointError, match="val/loss is nan"):
        module.on_validation_epoch_end()


# ---------------------------------------------------------------------------------------------- 9. MLflow
@pytest.mark.fresh_store
def test_two_fits_on_one_fresh_store_both_run_with_their_own_names(workdir):
    from datamodules.memory import MemoryDataModule

    args = tiny_fit_args(epochs=1)
    MemoryDataModule("data/cue", delay=4, num_episodes=12).prepare_data()  # the data first, the store fresh
    assert not (workdir / "mlflow.db").exists()
    procs = [subprocess.Popen([sys.executable, "-m", "mtil", *args, "--checkpoint.root_dir", f"ck{i}"], cwd=workdir,
                              env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-1500:] for o in outs]
    names = [r.info.run_name for r in runs(mlflow_client())]
    assert len(names) == 2 and len(set(names)) == 2


@pytest.mark.fresh_store
def test_store_of_an_older_schema_stops_with_the_upgrade_command(workdir):
    import sqlite3

    from mtil.tracking import prepare_store, resolve_tracking_uri

    uri = resolve_tracking_uri()
    prepare_store(uri)  # created once
    con = sqlite3.connect(workdir / "mlflow.db")
    con.execute("UPDATE alembic_version SET version_num = '451aebb31d03'")  # MLflow 1.x's first revision
    con.commit()
    con.close()
    # a fresh process, as a user's next fit (MLflow caches an opened store per process)
    done = subprocess.run([sys.executable, "-c", f"from mtil.tracking import prepare_store; prepare_store({uri!r})"],
                          capture_output=True, text=True, cwd=workdir, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode != 0
    assert re.search(r"older MLflow; back it up, then upgrade it once with: mlflow db upgrade sqlite:///", done.stderr), done.stderr[-1500:]
