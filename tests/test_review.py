"""What a reviewer reads: the closing lines of a fit, run names, the uploaded checkpoints, per-step metrics."""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from callbacks.eta import FitETA
from conftest import mlflow_client, tiny_fit_args
from mtil.cli import cli_main
from mtil.tracking import run_name_for, ui_hint

ROLLOUTS = ["--trainer.callbacks.every_n_epochs", "1", "--trainer.callbacks.episodes", "4", "--trainer.callbacks.video", "false"]


def test_a_fit_ends_with_which_run_how_good_and_where(workdir, capsys):
    cli_main(tiny_fit_args(epochs=2, extra=ROLLOUTS))
    capsys_out = capsys.readouterr().out.strip().splitlines()
    tail = capsys_out[-15:]
    text = "\n".join(tail)
    (run,) = mlflow_client().search_runs([mlflow_client().get_experiment_by_name("memory_cue").experiment_id])
    rid, name = run.info.run_id, run.info.run_name
    assert f"run        {name} ({rid}), experiment memory_cue: finished after 2 epochs" in text
    best = re.search(r"best       val/loss ([\d.e-]+) at epoch (\d+): (\S+)", text)
    assert best and Path(best.group(3)).is_file() and rid in best.group(3)
    assert abs(float(best.group(1)) - float(run.data.tags["best_val_loss"])) < 1e-4
    assert best.group(2) == run.data.tags["best_epoch"]
    # rollouts ran after epoch 0 (every epoch but the last) and at the end: both are in the summary
    assert re.search(r"rollouts   at the end \(epoch 1\): [\d.]+% success \(95% CI [\d.]+%-[\d.]+%\) over 4 episodes; best "
                     r"[\d.]+% at epoch [01]", text)
    assert f"open       mlflow ui --backend-store-uri sqlite:///{workdir}/mlflow.db, then " \
           f"http://127.0.0.1:5000/#/experiments/{run.info.experiment_id}/runs/{rid}?workflowType=machine_learning" in text
    assert f"evaluate   python -m mtil evaluate --ckpt_path {best.group(3)} --episodes 50" in text
    memory = re.search(r"memory     peak ([\d.]+) GB \(this process[^)]*\); this process alone: ([\d.]+) GB resident at most", text)
    assert memory and 0.1 < float(memory.group(2)) < 20 and float(run.data.tags["peak_memory_gb"]) == float(memory.group(1))
    assert run.data.tags["peak_rss_main_gb"] == memory.group(2)
    # after its first steps the fit said what the whole of it would take
    out = "\n".join(capsys_out)
    pace = re.search(r"pace       ([\d.e-]+) s/step on cpu \(\d+ threads?\) over 5 steps: an epoch \(3 steps\) ~ \d+ s, 1 epoch ~", out)
    assert pace and float(pace.group(1)) > 0 and run.data.tags["eta_at_start"].startswith(pace.group(1)), out[-2000:]
    # steps agree: the best checkpoint's name, its val/loss and the rollouts of the same epoch share one step
    step = int(re.search(r"step(\d+)", best.group(3)).group(1))
    val = {m.step: m.value for m in mlflow_client().get_metric_history(rid, "val/loss")}
    assert abs(val[step] - float(best.group(1))) < 1e-4, (step, val)
    assert {m.step for m in mlflow_client().get_metric_history(rid, "rollout/success_rate")} == set(val)
    assert min(m.step for m in mlflow_client().get_metric_history(rid, "lr")) >= 1  # after the first optimizer step


def test_the_pace_line_counts_to_max_steps_when_that_ends_the_fit_first(capsys):
    """The ETA of a fit cut by ``trainer.max_steps`` says so, instead of naming epochs it will not run."""
    trainer = SimpleNamespace(num_training_batches=6, max_epochs=300, current_epoch=0, max_steps=8, global_step=2, loggers=[])
    eta = FitETA()
    eta._report(trainer, SimpleNamespace(device=torch.device("cpu")), 389.0, 1)
    first = capsys.readouterr().out.splitlines()[0]
    assert re.fullmatch(r"pace       389 s/step on cpu \(\d+ threads?\) over 1 step: an epoch \(6 steps\) ~ 39 min, "
                        r"6 steps to max_steps ~ 39 min", first), first
    assert eta.estimate == {"seconds_per_step": 389.0, "seconds_to_finish": 389.0 * 6}
    trainer.max_steps = -1  # the epochs end it: 300 epochs of 6 steps
    eta._report(trainer, SimpleNamespace(device=torch.device("cpu")), 389.0, 1)
    assert capsys.readouterr().out.splitlines()[0].endswith(", 300 epochs ~ 8.1 days")


def test_the_pace_leaves_out_validation_and_rollouts_between_steps(monkeypatch, capsys):
    """Epochs of 3 steps of 10 s with 100 s of validation and rollouts after each: the pace over 5 steps is
    10 s/step (the line once counted the pause: 43 s/step over 3 steps)."""
    clock = [0.0]
    monkeypatch.setattr("callbacks.eta.time.monotonic", lambda: clock[0])
    trainer = SimpleNamespace(num_training_batches=3, max_epochs=4, current_epoch=0, max_steps=-1, global_step=0,
                              loggers=[], callback_metrics={}, sanity_checking=False)
    module, eta = SimpleNamespace(device=torch.device("cpu")), FitETA()
    eta.on_validation_end(trainer, module)  # the sanity check before the first step
    for epoch in range(3):
        trainer.current_epoch = epoch
        eta.on_train_epoch_start(trainer, module)
        for i in range(3):
            clock[0] += 10.0
            eta.on_train_batch_end(trainer, module, None, None, i)
        clock[0] += 100.0  # validation, rollouts, a checkpoint
        eta.on_validation_end(trainer, module)
    assert eta.estimate is not None and eta.estimate["seconds_per_step"] == pytest.approx(10.0)
    assert "pace       10 s/step on cpu" in capsys.readouterr().out
    with pytest.raises(ValueError, match="skip=0"):
        FitETA(skip=0)
    # a fit of three steps (max_steps 3, the way a config's cost is measured) says its pace when it ends
    short = FitETA()
    for i in range(3):
        clock[0] += 20.0
        short.on_train_batch_end(trainer, module, None, None, i)
    assert short.estimate is None
    short.on_train_end(trainer, module)
    line = capsys.readouterr().out.splitlines()[0]
    assert short.estimate == {"seconds_per_step": pytest.approx(20.0)}
    assert line.endswith("over 2 steps: an epoch (3 steps) ~ 60 s; 4 epochs ~ 4 min"), line


def test_without_a_progress_bar_a_fit_says_how_far_it_is_and_what_is_left(monkeypatch, capsys):
    """A fit resumed at step 6 of 30 (3 steps an epoch, 10 epochs): epochs of 30 s, 40 s of validation after every
    second; with ``every_s=50`` a line after epoch index 3 and 5, the time left from this fit's own pace,
    validation included; none after the last epoch, none with a progress bar, none for the sanity check."""
    clock = [0.0]
    monkeypatch.setattr("callbacks.eta.time.monotonic", lambda: clock[0])
    trainer = SimpleNamespace(num_training_batches=3, max_epochs=10, current_epoch=2, max_steps=-1, global_step=6,
                              estimated_stepping_batches=30, progress_bar_callback=None, sanity_checking=True,
                              callback_metrics={"val/loss": torch.tensor(9.0)}, loggers=[])
    module, eta = SimpleNamespace(device=torch.device("cpu")), FitETA(every_s=50)
    eta.on_validation_end(trainer, module)  # the sanity check: not a validation of this fit's weights
    trainer.sanity_checking = False
    eta.on_train_start(trainer, module)
    for epoch in range(2, 10):
        trainer.current_epoch = epoch
        eta.on_train_epoch_start(trainer, module)
        for i in range(3):
            clock[0] += 10.0
            trainer.global_step += 1
            eta.on_train_batch_end(trainer, module, None, None, i)
        if epoch % 2:
            clock[0] += 40.0
            trainer.callback_metrics = {"val/loss": torch.tensor(0.5 / epoch)}
            eta.on_validation_end(trainer, module)
        eta.on_train_epoch_end(trainer, module)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("progress")]
    assert lines[:2] == ["progress   4 of 10 epochs (step 12/30), val/loss 0.1667 at epoch 3, 2 min so far, ~5 min left",
                         "progress   6 of 10 epochs (step 18/30), val/loss 0.1 at epoch 5, 3 min so far, ~3 min left"]
    assert len(lines) == 3 and lines[2].startswith("progress   8 of 10 epochs (step 24/30)"), lines  # not after 10
    trainer.progress_bar_callback, trainer.current_epoch = object(), 5  # the bar says it already
    clock[0] += 1000.0
    eta.on_train_epoch_end(trainer, module)
    assert "progress" not in capsys.readouterr().out


def test_a_fit_logged_to_a_file_prints_progress_lines(workdir, monkeypatch, capsys):
    """Through the CLI, with the progress bar off (as compare.py runs fits): a line after each epoch but the last."""
    class EveryEpoch(FitETA):
        def __init__(self) -> None:
            super().__init__(every_s=0.0)

    monkeypatch.setattr("mtil.verbs.config.FitETA", EveryEpoch)
    cli_main(tiny_fit_args(epochs=3))
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("progress")]
    assert [re.sub(r"\(step.*", "", line) for line in lines] == ["progress   1 of 3 epochs ", "progress   2 of 3 epochs "], lines
    assert re.fullmatch(r"progress   2 of 3 epochs \(step 6/9\), val/loss [\d.e-]+ at epoch 1, \d+ s so far, ~\d+ s left",
                        lines[1]), lines


def test_run_names_say_what_ran_and_differ_with_the_same_seed(workdir):
    cli_main(tiny_fit_args(epochs=1))
    cli_main(tiny_fit_args(epochs=1))
    client = mlflow_client()
    runs = client.search_runs([client.get_experiment_by_name("memory_cue").experiment_id])
    names = [r.info.run_name for r in runs]
    assert len(set(names)) == 2 and all(re.fullmatch(r"memory-\d{8}-\d{6}-[0-9a-f]{4}", n) for n in names)
    # the learning rate of every step is a metric (charts by step or epoch: 'epoch' is logged beside it)
    lr = client.get_metric_history(runs[0].info.run_id, "lr")
    assert len(lr) >= 3 and lr[0].value < lr[-1].value  # warm-up
    assert client.get_metric_history(runs[0].info.run_id, "epoch")


def test_run_name_and_ui_hint_helpers():
    a, b = run_name_for("act_lowdim"), run_name_for("act_lowdim")
    assert a != b and a.startswith("act_lowdim-")
    assert ui_hint("http://mlflow.internal:5000/", "3", "abc") == \
        "http://mlflow.internal:5000/#/experiments/3/runs/abc?workflowType=machine_learning"


def test_the_run_records_its_dataset_and_system_metrics(workdir, monkeypatch):
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "0.5")
    cli_main(tiny_fit_args(epochs=3))
    client = mlflow_client()
    (run,) = client.search_runs([client.get_experiment_by_name("memory_cue").experiment_id])
    (inp,) = client.get_run(run.info.run_id).inputs.dataset_inputs
    assert inp.dataset.name == "MemoryDataModule:cue" and len(inp.dataset.digest) == 16
    assert json.loads(inp.dataset.source)["uri"] == str(workdir / "data" / "cue")
    counts = json.loads(inp.dataset.profile)["trajectories"]
    assert counts["train"] + counts["val"] == 12 and counts["val"] >= 1
    assert [t.value for t in inp.tags if t.key == "mlflow.data.context"] == ["training"]
    assert any(k.startswith("system/cpu_utilization") for k in client.get_run(run.info.run_id).data.metrics)
    # the UI opens the experiment in its model-training view, not as GenAI "Evaluations"
    assert client.get_experiment(run.info.experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"


def test_a_run_id_resumes_from_the_uploaded_last_checkpoint(workdir):
    import shutil

    from mtil.checkpoints import load_checkpoint, resolve_ckpt_path

    cli_main(tiny_fit_args(epochs=1))
    client = mlflow_client()
    (run,) = client.search_runs([client.get_experiment_by_name("memory_cue").experiment_id])
    rid, root = run.info.run_id, workdir / "checkpoints" / "memory_cue"
    shutil.rmtree(root / rid)  # not on this disk any more: fetched from the run's artifacts
    got = resolve_ckpt_path(rid, root)
    assert got == root / rid / "last.ckpt" and load_checkpoint(got)["mtil_mlflow"]["run_id"] == rid


def test_the_best_policy_is_an_mlflow_model_loadable_in_one_line_and_registered(workdir, capsys):
    import torch

    from mtil.checkpoints import load_checkpoint
    from mtil.models import load_policy
    from mtil.verbs import evaluate

    cli_main(tiny_fit_args(epochs=2, extra=["--trainer.logger.init_args.registered_model_name", "memory-policy"]))
    out = capsys.readouterr().out
    client = mlflow_client()
    exp = client.get_experiment_by_name("memory_cue").experiment_id
    (run,) = client.search_runs([exp])
    (model,) = client.search_logged_models([exp])
    assert model.name == "policy" and str(model.status) == "READY", model.status
    assert model.source_run_id == run.info.run_id and run.data.tags["best_model"] == f"models:/{model.model_id}"
    assert abs(model.metrics[0].value - float(run.data.tags["best_val_loss"])) < 1e-5  # on the Models tab
    assert f"model      models:/{model.model_id}: from mtil.models import load_policy" in out
    # the one-liner: weights only, the best checkpoint's weights, without the optimizer state
    policy = load_policy(f"models:/{model.model_id}")
    best = load_checkpoint(run.data.tags["best_checkpoint_local"])
    want = {k[len("policy."):]: v for k, v in best["state_dict"].items() if k.startswith("policy.")}
    got = policy.state_dict()
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want) and not policy.training
    # registered: version 1 of the named model, pointing at this run's model; evaluate takes the registry URI
    (version,) = client.search_model_versions("name='memory-policy'")
    assert int(version.version) == 1 and version.run_id == run.info.run_id and version.source == f"models:/{model.model_id}"
    summary = evaluate.main(["--ckpt_path", "models:/memory-policy/1", "--episodes", "2", "--no_mlflow",
                             "--checkpoint_root", "checkpoints/memory_cue"])
    assert summary["completed"] == 2
    (stored,) = list(Path(workdir).glob("checkpoints/memory_cue/_models/*/policy.ckpt"))  # fetched for evaluate
    assert "optimizer_states" not in load_checkpoint(stored) and "state_dict" in load_checkpoint(stored)
    # the finished run resumed with nothing left to train (a SIGTERM after its last step, then the same command
    # with --ckpt_path last): its best checkpoint is unchanged, so no second model, version or best/val_loss
    cli_main(tiny_fit_args(epochs=2, extra=["--trainer.logger.init_args.registered_model_name", "memory-policy",
                                            "--ckpt_path", "last"]))
    assert [m.model_id for m in client.search_logged_models([exp])] == [model.model_id]
    assert len(client.search_model_versions("name='memory-policy'")) == 1
    assert len(client.get_metric_history(run.info.run_id, "best/val_loss")) == 1


def test_runs_lists_fits_and_marks_a_killed_run_killed(workdir, capsys):
    import subprocess
    import sys

    from mtil.checkpoints import write_run_marker
    from mtil.verbs import runs

    cli_main(tiny_fit_args(epochs=1))
    client = mlflow_client()
    exp = client.get_experiment_by_name("memory_cue").experiment_id
    (done,) = client.search_runs([exp])
    # a fit that was kill -9'd: MLflow still says RUNNING, its marker names a process that is gone
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    killed = client.create_run(exp, run_name="memory-killed").info.run_id
    write_run_marker(workdir / "checkpoints" / "memory_cue" / killed, killed, "memory-killed",
                     f"sqlite:///{workdir}/mlflow.db")
    marker = workdir / "checkpoints" / "memory_cue" / killed / "run.json"
    marker.write_text(marker.read_text().replace(f'"pid": {__import__("os").getpid()}', f'"pid": {dead.pid}'))
    capsys.readouterr()
    rows = runs.main([])
    text = capsys.readouterr().out
    by_id = {r["run_id"]: r for r in rows}
    assert by_id[killed]["status"] == "KILLED" and client.get_run(killed).info.status == "KILLED"
    assert client.get_run(killed).info.end_time is not None
    assert by_id[done.info.run_id]["status"] == "FINISHED" and by_id[done.info.run_id]["epoch"] == 1
    assert by_id[done.info.run_id]["best"].startswith(done.data.tags["best_val_loss"])
    assert rows[0]["run_id"] == killed  # newest first
    assert f"set KILLED (their process is gone): {killed}" in text and "memory-killed" in text
    assert int(client.get_run(done.info.run_id).data.tags["active_seconds"]) >= 0
