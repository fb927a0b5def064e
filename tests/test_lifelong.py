"""The lifelong protocol: LIBERO's metrics on a hand-made matrix, EWC, and a real two-task run on memory tasks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from conftest import REPO, mlflow_client
from mtil.lifelong.ewc import EWC
from mtil.lifelong.metrics import kept_curve, lifelong_metrics
from mtil.verbs.lifelong import main as lifelong_main


def test_metrics_equal_libero_definitions_by_hand():
    curves = [[0.0, 0.4, 0.8, 0.6], [0.2, 0.6, 0.6, 0.9], [0.1, 0.5, 0.3, 0.2]]
    # rows: after task τ; columns: task k (the diagonal comes from the curves' maxima)
    success = np.array([[0.8, 0, 0], [0.5, 0.9, 0], [0.3, 0.6, 0.5]])
    # kept curves: task 0 peaks at 0.8 (epoch 2) -> [0, .4, .8, .8]; task 1 -> [.2, .6, .6, .9]; task 2 -> [.1, .5, .5, .5]
    fwt = [(0 + .4 + .8 + .8) / 4, (.2 + .6 + .6 + .9) / 4, (.1 + .5 + .5 + .5) / 4]
    nbt = [((.8 - .5) + (.8 - .3)) / 2, (.9 - .6) / 1]
    auc = [(fwt[0] + .5 + .3) / 3, (fwt[1] + .6) / 2, fwt[2] / 1]
    m = lifelong_metrics(curves, success)
    assert m["fwt_per_task"] == pytest.approx(fwt) and m["fwt"] == pytest.approx(np.mean(fwt))
    assert m["nbt_per_task"] == pytest.approx(nbt) and m["nbt"] == pytest.approx(np.mean(nbt))
    assert m["auc_per_task"] == pytest.approx(auc) and m["auc"] == pytest.approx(np.mean(auc))
    assert kept_curve([0.2, 0.7, 0.7, 0.1]) == ([0.2, 0.7, 0.7, 0.7], 0.7, 1)  # the first maximum is kept
    with pytest.raises(ValueError, match="shape"):
        lifelong_metrics(curves, success[:2])


def test_ewc_penalty_is_zero_at_the_anchor_and_grows_with_fisher_weighted_distance():
    from mtil.module import MTILModule
    from mtil.nn.backbone import BackboneConfig
    from mtil.batch import pad_trajectories

    module = MTILModule({"s": [3]}, 2, chunk_size=2, backbone=BackboneConfig(d_model=8, n_layers=1, d_state=4, headdim=4))
    batch = pad_trajectories([{"obs": {"s": torch.randn(5, 3)}, "action": torch.randn(5, 2), "index": 0}])
    ewc = EWC(strength=10.0)
    ewc.consolidate(module, [batch])
    assert all((f >= 0).all() for f in ewc.fisher.values()) and any(f.sum() > 0 for f in ewc.fisher.values())
    assert float(ewc(module.policy)) == 0.0
    name, p = next((n, p) for n, p in module.policy.named_parameters() if ewc.fisher[n].sum() > 0)
    with torch.no_grad():
        p.add_(1.0)
    # LIBERO's penalty: e_lambda * sum F (theta - theta*)^2 (no 1/2)
    assert float(ewc(module.policy)) == pytest.approx(10.0 * float(ewc.fisher[name].sum()), rel=1e-5)


def test_ewc_fisher_is_the_mean_squared_batch_gradient_and_decays_online():
    from mtil.module import MTILModule
    from mtil.nn.backbone import BackboneConfig
    from mtil.batch import pad_trajectories

    module = MTILModule({"s": [3]}, 2, chunk_size=2, backbone=BackboneConfig(d_model=8, n_layers=1, d_state=4, headdim=4))
    batches = [pad_trajectories([{"obs": {"s": torch.randn(4, 3)}, "action": torch.randn(4, 2), "index": i}]) for i in range(3)]
    by_hand = {n: torch.zeros_like(p) for n, p in module.policy.named_parameters()}
    for b in batches:
        module.zero_grad()
        module.model_step(b)[0].backward()
        for n, p in module.policy.named_parameters():
            by_hand[n] += p.grad**2 / 3
    ewc = EWC(strength=1.0, gamma=0.5)
    ewc.consolidate(module, iter(batches), device="cpu")
    for n, f in by_hand.items():
        torch.testing.assert_close(ewc.fisher[n], f)
    ewc.consolidate(module, batches)  # same weights, same batches: F = 0.5 F + F
    for n, f in by_hand.items():
        torch.testing.assert_close(ewc.fisher[n], 1.5 * f)


@pytest.mark.parametrize("key, value", [("eval_every", 0), ("episodes", 0), ("ewc_gamma", 1.5), ("fisher_batches", 0),
                                        ("tasks", [1, 1]), ("ewc_strength", -1.0)])
def test_lifelong_config_is_validated(key, value):
    from mtil.lifelong.config import LifelongConfig

    with pytest.raises(ValueError, match=rf"lifelong\.{key} must be"):
        LifelongConfig(**{key: value})


def two_memory_tasks(workdir, strategy: str) -> str:
    task = lambda name, **kw: {"class_path": "datamodules.memory.MemoryDataModule",  # noqa: E731
                               "init_args": {"data_dir": f"data/{name}", "num_episodes": 12, "batch_size": 4, **kw}}
    cfg = {
        "base": str(REPO / "conf" / "memory.yaml"),
        "data": {"class_path": "datamodules.multitask.MultiTaskDataModule",
                 "init_args": {"tasks": [task("cue", task="cue", delay=4), task("seq", task="sequence", dwell=2)],
                               "names": ["cue", "sequence"], "batch_size": 4}},
        "lifelong": {"strategy": strategy, "eval_every": 1, "episodes": 4, "fisher_batches": 2, "ewc_strength": 100.0,
                     "output": f"lifelong_{strategy}.json"},
    }
    path = workdir / f"lifelong_{strategy}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


TINY = ["--trainer.max_epochs", "2", "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
        "--trainer.log_every_n_steps", "1", "--trainer.callbacks.every_n_epochs", "0", "--trainer.callbacks.episodes", "2",
        "--model.backbone.d_model", "16", "--model.backbone.d_state", "8", "--model.backbone.headdim", "8",
        "--model.encoder.lowdim_hidden", "16"]


@pytest.mark.slow
def test_lifelong_run_on_two_tasks_logs_matrix_metrics_and_child_runs(workdir):
    result = lifelong_main(["--config", two_memory_tasks(workdir, "ewc"), *TINY])
    S = np.array(result["success_matrix"])
    assert S.shape == (2, 2) and S[0, 1] == 0 and [len(c) for c in result["curves"]] == [3, 3]  # epochs 0, 1, 2
    assert S[0, 0] == max(result["curves"][0]) and S[1, 1] == max(result["curves"][1])
    assert result["fwt"] == pytest.approx(lifelong_metrics(result["curves"], S)["fwt"])
    assert json.loads((workdir / "lifelong_ewc.json").read_text())["auc"] == pytest.approx(result["auc"])
    client = mlflow_client()
    parent = client.get_run(result["mlflow_run_id"])
    assert parent.info.status == "FINISHED" and {"lifelong/fwt", "lifelong/nbt", "lifelong/auc"} <= set(parent.data.metrics)
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"lifelong.json", "success_matrix.png"}
    children = client.search_runs([parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert sorted(r.data.tags["mtil.lifelong_task"] for r in children) == ["0", "1"]
    second = next(r for r in children if r.data.tags["mtil.lifelong_task"] == "1")
    first = next(r for r in children if r.data.tags["mtil.lifelong_task"] == "0")
    assert second.data.metrics["train/regularizer_epoch"] > 0 and "train/regularizer_epoch" not in first.data.metrics
    # only the protocol evaluates: no rollout callback's fit-end pass in the tasks' runs
    assert not any(k.startswith("rollout/") for r in children for k in r.data.metrics)

    seq = lifelong_main(["--config", two_memory_tasks(workdir, "sequential"), *TINY])
    runs = client.search_runs([parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{seq['mlflow_run_id']}'")
    assert len(runs) == 2 and all("train/regularizer_epoch" not in r.data.metrics for r in runs)


@pytest.mark.slow
def test_protocol_crashed_at_task_2_continues_there_with_the_same_results(workdir, monkeypatch):
    from mtil.lifelong import protocol

    config = two_memory_tasks(workdir, "ewc")
    full = lifelong_main(["--config", config, *TINY, "--checkpoint.root_dir", "ck_full"])
    real = protocol.SuccessCurve.on_train_start

    def crash_on_task_1(self, trainer, pl_module):
        if self.task == 1:
            raise RuntimeError("power cut")
        real(self, trainer, pl_module)

    monkeypatch.setattr(protocol.SuccessCurve, "on_train_start", crash_on_task_1)
    with pytest.raises(RuntimeError, match="power cut"):
        lifelong_main(["--config", config, *TINY, "--checkpoint.root_dir", "ck_crash"])
    monkeypatch.setattr(protocol.SuccessCurve, "on_train_start", real)
    (state,) = (workdir / "ck_crash" / "lifelong").glob("*/lifelong_state.pt")
    resumed = lifelong_main(["--config", config, *TINY, "--checkpoint.root_dir", "ck_crash", "--ckpt_path", "last"])
    assert resumed["mlflow_run_id"] == state.parent.name  # the same parent run, finished now
    assert resumed["success_matrix"] == full["success_matrix"] and resumed["curves"] == full["curves"]
    assert resumed["nbt"] == full["nbt"] and resumed["auc"] == full["auc"]
    assert mlflow_client().get_run(resumed["mlflow_run_id"]).info.status == "FINISHED"



@pytest.mark.slow
def test_sigterm_in_task_2_stops_the_protocol_killed_with_143_and_it_goes_on_there(workdir, monkeypatch, capsys):
    """A scheduler's SIGTERM during the second task's fit: exit status 143 (Lightning's own is 0), the parent run
    KILLED, the first task's state kept; --ckpt_path last trains task 2 and finishes the same parent run."""
    import os
    import signal

    from mtil.lifelong import protocol

    config = two_memory_tasks(workdir, "ewc")
    real = protocol.SuccessCurve.on_train_start

    def preempt_task_1(self, trainer, pl_module):
        if self.task == 1:
            os.kill(os.getpid(), signal.SIGTERM)  # Lightning's handler notes it; the fit stops after this batch
        real(self, trainer, pl_module)

    monkeypatch.setattr(protocol.SuccessCurve, "on_train_start", preempt_task_1)
    with pytest.raises(SystemExit) as stopped:
        lifelong_main(["--config", config, *TINY, "--checkpoint.root_dir", "ck_term"])
    assert stopped.value.code == 143
    (state,) = (workdir / "ck_term" / "lifelong").glob("*/lifelong_state.pt")
    assert f"stopped by SIGTERM in task 2/2; the 1 finished task in {state.relative_to(workdir)}: --ckpt_path last goes on from task 2" \
        in capsys.readouterr().err
    client = mlflow_client()
    assert client.get_run(state.parent.name).info.status == "KILLED"
    monkeypatch.setattr(protocol.SuccessCurve, "on_train_start", real)
    resumed = lifelong_main(["--config", config, *TINY, "--checkpoint.root_dir", "ck_term", "--ckpt_path", "last"])
    assert resumed["mlflow_run_id"] == state.parent.name and np.array(resumed["success_matrix"]).shape == (2, 2)
    assert client.get_run(state.parent.name).info.status == "FINISHED"

def test_invalid_lifelong_section_stops_before_training(workdir):
    with pytest.raises(SystemExit, match=r"lifelong\.eval_every must be >= 1, got 0"):
        lifelong_main(["--config", two_memory_tasks(workdir, "ewc"), *TINY, "--lifelong.eval_every", "0"])


def test_unknown_lifelong_option_is_named(workdir):
    with pytest.raises(SystemExit, match="ewc_strenght"):
        lifelong_main(["--config", two_memory_tasks(workdir, "ewc"), "--lifelong.ewc_strenght", "1"])


def test_lifelong_protocol_trains_a_baseline_with_ewc(workdir):
    """The protocol is policy-agnostic: ACT (window-trained) through two tasks, its EWC penalty active on task 2."""
    act = ["--model.class_path", "mtil.baselines.act.ACTModule", "--model.chunk_size", "4", "--model.hidden", "16",
           "--model.ff", "32", "--model.heads", "2", "--model.enc_layers", "1", "--model.vae_layers", "1",
           "--model.latent_dim", "4", "--model.windows_per_batch", "32"]
    result = lifelong_main(["--config", two_memory_tasks(workdir, "ewc"), *TINY[:12], *act])
    S = np.array(result["success_matrix"])
    assert S.shape == (2, 2) and np.isfinite(result["auc"])
    client = mlflow_client()
    parent = client.get_run(result["mlflow_run_id"])
    children = client.search_runs([parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    second = next(r for r in children if r.data.tags["mtil.lifelong_task"] == "1")
    assert second.data.metrics["train/regularizer_epoch"] > 0
    assert second.data.params["model.class_path"] == "mtil.baselines.act.ACTModule"
