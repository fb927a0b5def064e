"""The few lines a run ends with: which run, how good, where it is, and how to look at it.

    run        memory-20261213-171500-3fa2 (5f0c...), experiment memory_cue: finished after 80 epochs (912 s fitting)
    best       val/loss 0.0123 at epoch 67: checkpoints/memory_cue/5f0c.../epoch067-step000804.ckpt
    model      models:/m-7d1e...: from mtil.models import load_policy; policy = load_policy('models:/m-7d1e...')
    rollouts   at the end (epoch 79): 96.0% success (95% CI 86.5-98.9%) over 50 episodes; best 98.0% at epoch 49
    memory     peak 0.91 GB (this process, anonymous + shared memory; sampled every 0.5 s); this process alone: 0.93 GB ...
    open       mlflow ui --backend-store-uri sqlite:////work/mlflow.db, then http://127.0.0.1:5000/#/experiments/1/runs/5f0c...
    evaluate   python -m mtil evaluate --ckpt_path checkpoints/memory_cue/5f0c.../epoch067-step000804.ckpt --episodes 50
"""

from __future__ import annotations

import shlex
from typing import Any

from callbacks.checkpointing import best_epoch
from callbacks.memory import PeakMemory
from callbacks.rollout import RolloutCallback
from mtil.tracking import mlflow_logger, ui_hint


def success_text(s: dict[str, Any]) -> str:
    if not s.get("completed"):
        return f"no result: all {s.get('errors', '?')} episodes errored"
    lo, hi = s["success_ci95"]
    errors = f", {s['errors']} errored" if s.get("errors") else ""
    return f"{s['success_rate']:.1%} success (95% CI {lo:.1%}-{hi:.1%}) over {s['completed']} episodes{errors}"


def fit_summary(trainer: Any) -> str:
    """The closing lines of a fit, from the trainer's logger, checkpoint callback and rollout callback."""
    lines = []
    logger = mlflow_logger(trainer)
    epochs = trainer.current_epoch  # epochs completed, once fit has ended
    status = "stopped early" if trainer.max_epochs and 0 < epochs < trainer.max_epochs else "finished"
    if logger is not None:
        run = logger.experiment.get_run(logger.run_id)
        name = getattr(logger, "_run_name", None) or run.info.run_name
        exp = logger.experiment.get_experiment(logger.experiment_id).name
        active = run.data.tags.get("active_seconds")
        took = f" ({int(active)} s fitting)" if active else ""
        lines.append(f"run        {name} ({logger.run_id}), experiment {exp}: {status} after {epochs} epoch{'s' if epochs != 1 else ''}{took}")
    ckpt = trainer.checkpoint_callback
    best = getattr(ckpt, "best_model_path", "") if ckpt is not None else ""
    if best:
        score = ckpt.best_model_score
        lines.append(f"best       {ckpt.monitor} {float(score):.6g} at epoch {best_epoch(best)}: {best}" if score is not None
                     else f"best       {best}")
    elif ckpt is not None:
        lines.append(f"best       no checkpoint kept by {ckpt.monitor} (no validation ran); last: {ckpt.last_model_path or '-'}")
    rollout = next((cb for cb in trainer.callbacks if isinstance(cb, RolloutCallback)), None)
    if rollout is not None and rollout.history:
        last = rollout.history[-1]
        text = f"rollouts   at the end (epoch {last['epoch']}): {success_text(last)}"
        done = [h for h in rollout.history if h.get("completed")]
        if len(rollout.history) > 1 and done:
            top = max(done, key=lambda h: h["success_rate"])
            text += f"; best {top['success_rate']:.1%} at epoch {top['epoch']}"
        lines.append(text)
    memory = next((cb for cb in trainer.callbacks if isinstance(cb, PeakMemory)), None)
    if memory is not None and memory.summary():
        lines.append(memory.summary())
    uri = getattr(ckpt, "best_model_uri", None)
    if uri:
        lines.append(f"model      {uri}: from mtil.models import load_policy; policy = load_policy({uri!r})")
    if logger is not None:
        lines.append(f"open       {ui_hint(logger._tracking_uri, logger.experiment_id, logger.run_id)}")
    if best:
        episodes = rollout.episodes if rollout is not None else 50
        lines.append(f"evaluate   python -m mtil evaluate --ckpt_path {shlex.quote(best)} --episodes {max(episodes, 50)}")
    return "\n".join(lines)
