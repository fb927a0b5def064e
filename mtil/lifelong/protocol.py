"""LIBERO's lifelong-learning protocol: tasks one after another, EWC or plain sequential fine-tuning, success on
every task seen so far after each, and FWT / NBT / AUC (``mtil.lifelong.metrics``). Each task is one ``fit`` in
its own MLflow run, a child of the protocol's run, which holds the success matrix, the curves and the three
metrics. ``python -m mtil lifelong`` (``mtil.verbs.lifelong``) runs it from a config.
"""

from __future__ import annotations

import copy
import itertools
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException
from torch import Tensor, nn

from mtil.checkpoints import load_checkpoint
from mtil.files import write_json, write_torch
from mtil.lifelong.config import LifelongConfig
from mtil.lifelong.ewc import EWC
from mtil.lifelong.metrics import lifelong_metrics
from mtil.rollout import check_env, episode_seeds, run_episodes_parallel, summarize
from mtil.tracking import resolve_tracking_uri, ui_hint


def evaluate_task(policy: nn.Module, dm: Any, task: int, cfg: LifelongConfig) -> float:
    factory = dm.env_factory(task=task)
    if factory is None:
        raise SystemExit(f"error: {type(dm).__name__} has no environment for task {task}")
    results, _ = run_episodes_parallel(copy.deepcopy(policy).cpu(), factory, episode_seeds(cfg.seed + task, cfg.episodes),
                                       None, None, cfg.num_workers, 3600.0)
    summary = summarize(results)
    if summary["errors"]:  # a lifelong metric is never computed from an errored evaluation
        raise RuntimeError(f"lifelong: task {task}: {summary['errors']} of {cfg.episodes} evaluation episodes errored "
                           f"(the simulator, not the policy), so no success rate; the first: {summary['error_messages'][:1]}")
    return float(summary["success_rate"])


class SuccessCurve(L.Callback):
    """Evaluates the current task every ``eval_every`` epochs (and before the first) and keeps the weights of
    the first best success (LIBERO keeps those and carries them to the next task). ``report(metrics, epoch)``
    sends the success to the protocol's MLflow run (not ``log``: Lightning binds the module's log there)."""

    def __init__(self, dm: Any, task: int, cfg: LifelongConfig, report: Callable[[dict[str, float], int], None]) -> None:
        self.dm, self.task, self.cfg, self.report = dm, task, cfg, report
        self.curve: list[float] = []
        self.best_state: dict[str, Tensor] | None = None

    def _evaluate(self, pl_module: Any, epoch: int) -> None:
        success = evaluate_task(pl_module.policy, self.dm, self.task, self.cfg)
        if not self.curve or success > max(self.curve):
            self.best_state = {k: v.detach().clone() for k, v in pl_module.policy.state_dict().items()}
        self.curve.append(success)
        self.report({f"lifelong/task_{self.task}/success": success}, epoch)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._evaluate(pl_module, 0)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        e = trainer.current_epoch + 1
        if e % self.cfg.eval_every == 0 or e == trainer.max_epochs:
            self._evaluate(pl_module, e)


# one task's (trainer, module) from its MLflow run name, run tags (JSON) and experiment name
BuildFit = Callable[[str, str, str], tuple[L.Trainer, Any]]


STATE_FILE = "lifelong_state.pt"


def run(cfg: LifelongConfig, dm0: Any, build_fit: BuildFit, exp_name: str = "lifelong", state_dir: str | Path | None = None,
        resume_from: str | Path | None = None) -> dict[str, Any]:
    """The protocol over the tasks of ``dm0`` (a data module with ``num_tasks``, ``task_names``,
    ``select_task(k)``, ``env_factory(task=k)``); ``build_fit`` makes each task's trainer and module (the verb
    builds them from the config, so every task trains as ``fit`` would).

    After each task the protocol's state (the kept weights, the EWC Fisher and anchor, the success matrix and
    curves so far) goes to ``<state_dir>/<parent run id>/lifelong_state.pt``; ``resume_from`` such a file continues
    a crashed protocol at the task after the last one finished, in the same parent MLflow run."""
    import mlflow

    if dm0.num_tasks < 2 and cfg.tasks is None:
        raise SystemExit(f"error: {type(dm0).__name__} serves {dm0.num_tasks} task; the lifelong protocol needs a task "
                         "sequence (LiberoDataModule on a suite folder, or MultiTaskDataModule)")
    order = list(cfg.tasks) if cfg.tasks is not None else list(range(dm0.num_tasks))
    if sorted(set(order)) != sorted(order) or not all(0 <= t < dm0.num_tasks for t in order):
        raise SystemExit(f"error: lifelong.tasks {order} must be distinct task indices below {dm0.num_tasks}")
    names = [dm0.task_names[t] for t in order]
    K = len(order)
    factory = dm0.env_factory(task=order[0])
    if factory is None:
        raise SystemExit(f"error: {type(dm0).__name__} has no environment for task {order[0]}")
    try:  # one reset before anything is trained: a simulator that cannot start stops the protocol now
        check_env(factory, dm0.env_hint() if hasattr(dm0, "env_hint") else "")
    except RuntimeError as e:
        raise SystemExit(f"error: lifelong: {e}") from e

    uri = resolve_tracking_uri(os.environ.get("MLFLOW_TRACKING_URI"))
    client = mlflow.MlflowClient(uri)
    ewc = EWC(cfg.ewc_strength, cfg.ewc_gamma) if cfg.strategy == "ewc" else None
    success = np.zeros((K, K))
    curves: list[list[float]] = []
    state: dict[str, Tensor] | None = None
    first = 0
    if resume_from is not None:
        saved = load_checkpoint(resume_from)
        if saved.get("order") != order or saved.get("strategy") != cfg.strategy:
            raise SystemExit(f"error: lifelong: {resume_from} was made for tasks {saved.get('order')} with "
                             f"{saved.get('strategy')!r}, not tasks {order} with {cfg.strategy!r}")
        parent, first = saved["parent"], int(saved["done"])
        success, curves, state = saved["success"].numpy().astype(float), [list(c) for c in saved["curves"]], saved["kept"]
        if ewc is not None:
            ewc.fisher, ewc.anchor = dict(saved["fisher"]), dict(saved["anchor"])
        client.update_run(parent, status="RUNNING")
        print(f"[lifelong] resuming MLflow run {parent} at task {first + 1}/{K} (tasks 1-{first} done, from {resume_from})")
    else:
        exp = client.get_experiment_by_name(exp_name)
        exp_id = exp.experiment_id if exp else client.create_experiment(exp_name)
        parent = client.create_run(exp_id, run_name=f"lifelong-{cfg.strategy}", tags={"mtil.kind": "lifelong"}).info.run_id
        for k, v in asdict(cfg).items():
            client.log_param(parent, f"lifelong.{k}", json.dumps(v))
        client.log_param(parent, "lifelong.task_names", json.dumps(names))
    state_path = Path(state_dir) / parent / STATE_FILE if state_dir is not None else None
    t0 = time.monotonic()
    try:
        for stage, task in enumerate(order):
            if stage < first:
                continue
            print(f"[lifelong] task {stage + 1}/{K}: {names[stage]} ({cfg.strategy})", flush=True)
            tags = json.dumps({"mlflow.parentRunId": parent, "mtil.lifelong_task": str(task)})
            trainer, module = build_fit(f"task{stage}-{names[stage]}"[:200], tags, exp_name)
            dm = dm0  # the task's config is the same: keep the splits and statistics of dm0
            dm.select_task(task)
            if state is not None:
                module.policy.load_state_dict(state)
            if ewc is not None and ewc.fisher:
                module.regularizers.append(ewc)

            def log(metrics: dict[str, float], step: int) -> None:
                for name, value in metrics.items():
                    client.log_metric(parent, name, value, step=step)

            curve_cb = SuccessCurve(dm, task, cfg, log)
            trainer.callbacks.append(curve_cb)
            trainer.fit(module, datamodule=dm)
            if trainer.received_sigterm:  # after the task's last step: the next task's fit would forget it
                raise SIGTERMException
            curves.append(curve_cb.curve)
            module.policy.load_state_dict(curve_cb.best_state)
            state = {k: v.detach().clone() for k, v in module.policy.state_dict().items()}
            success[stage, stage] = max(curve_cb.curve)
            for prev in range(stage):
                success[stage, prev] = evaluate_task(module.policy, dm, order[prev], cfg)
            for prev in range(stage + 1):
                client.log_metric(parent, f"lifelong/success/after_{stage}/task_{prev}", float(success[stage, prev]))
            print(f"[lifelong] after task {stage + 1}: success on tasks so far {success[stage, : stage + 1].round(3).tolist()}", flush=True)
            if ewc is not None and stage < K - 1:
                loader = dm.train_dataloader()
                batches = loader if cfg.fisher_batches is None else itertools.islice(loader, cfg.fisher_batches)
                ewc.consolidate(module, batches, device=trainer.strategy.root_device)
            if state_path is not None:
                write_torch(state_path, {  # plain data: loads with weights_only=True
                    "parent": parent, "order": order, "strategy": cfg.strategy, "done": stage + 1,
                    "success": torch.tensor(success), "curves": curves, "kept": state,
                    "fisher": dict(ewc.fisher) if ewc is not None else {}, "anchor": dict(ewc.anchor) if ewc is not None else {},
                })
        metrics = lifelong_metrics(curves, success)
        result = {"tasks": order, "task_names": names, "strategy": cfg.strategy, "success_matrix": success.tolist(),
                  "curves": curves, "eval_every": cfg.eval_every, "episodes": cfg.episodes, **metrics,
                  "seconds": time.monotonic() - t0, "mlflow_run_id": parent}
        for key in ("fwt", "nbt", "auc"):
            client.log_metric(parent, f"lifelong/{key}", metrics[key])
        client.log_dict(parent, result, "lifelong.json")
        with tempfile.TemporaryDirectory() as tmp:
            plot = success_matrix_plot(success, names, Path(tmp) / "success_matrix.png")
            client.log_artifact(parent, str(plot))
        client.set_terminated(parent)
    except SIGTERMException:  # stopped on request: the tasks done so far are in the state file
        client.set_terminated(parent, status="KILLED")
        kept = (f"the {stage} finished task{'s' if stage > 1 else ''} in {state_path}: --ckpt_path last goes on from task {stage + 1}"
                if state_path is not None and stage else "no task had finished: the same command starts again")
        print(f"[lifelong] stopped by SIGTERM in task {stage + 1}/{K}; {kept}", file=sys.stderr, flush=True)
        raise
    except BaseException:
        client.set_terminated(parent, status="FAILED")
        raise
    print(f"[lifelong] FWT {metrics['fwt']:.3f}  NBT {metrics['nbt']:.3f}  AUC {metrics['auc']:.3f}  (MLflow run {parent})\n"
          f"[lifelong] open {ui_hint(uri, client.get_run(parent).info.experiment_id, parent)}")
    if cfg.output:
        write_json(cfg.output, result)
    return result


def success_matrix_plot(success: np.ndarray, names: Sequence[str], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = len(names)
    masked = np.ma.masked_where(np.triu(np.ones((K, K)), 1).astype(bool), success)
    fig, ax = plt.subplots(figsize=(1.2 + 0.6 * K, 1.0 + 0.6 * K))
    im = ax.imshow(masked, vmin=0, vmax=1, cmap="viridis")
    for t in range(K):
        for k in range(t + 1):
            ax.text(k, t, f"{success[t, k]:.2f}", ha="center", va="center", color="w", fontsize=8)
    ax.set_xlabel("evaluated task")
    ax.set_ylabel("after learning task")
    ax.set_xticks(range(K))
    ax.set_yticks(range(K))
    fig.colorbar(im, ax=ax, label="success")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
