"""Periodic simulated rollouts of the policy being trained, logged to MLflow.

Every ``every_n_epochs`` validation epochs (and once when fit ends) the callback runs ``episodes`` seeded
episodes of the current policy through ``step`` + aggregation and logs ``rollout/success_rate``,
``rollout/stage_{i}_success``, ``rollout/mean_return``, ``rollout/mean_length`` and ``rollout/errors``, plus a
video of the first episode (``rollouts/epoch_XXX.mp4``) when the environment renders. The environment comes
from ``env_factory`` or, by default, from the data module's ``env_factory()``, so any benchmark plugs in.
A crashing environment is logged as errors (and a warning), never fatal; episodes have a deadline.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn

from mtil.tracking import logger_step, mlflow_logger
from mtil.rollout import AggregationConfig, check_env, episode_seeds, run_episodes_parallel, summarize
from mtil.video import write_video


class RolloutCallback(L.Callback):
    """
    Args:
        every_n_epochs: run at the end of validation when the training epoch count is a multiple of n
            (so n should be a multiple of ``trainer.check_val_every_n_epoch``); 0: only at the end of fit.
        episodes: episodes per evaluation, on the same seeds each time.
        seed: the episode seeds are drawn from it (as ``python -m mtil evaluate --seed`` does).
        aggregation: temporal ensembling or chunk execution; None: the policy's own (``default_aggregation``:
            Diffusion Policy executes 8-step chunks), else temporal ensembling with m = 0.01.
        max_steps: step limit per episode (None: the environment's ``horizon``).
        num_workers: worker processes for the episodes (0: in the trainer's process).
        timeout_s: deadline for one evaluation; episodes still running then count as errors.
        video: log a video of the first episode when the environment renders.
        env_factory: ``(render_mode=None) -> env``; None takes the data module's.
    """

    def __init__(
        self,
        every_n_epochs: int = 10,
        episodes: int = 20,
        seed: int = 0,
        aggregation: AggregationConfig | None = None,
        max_steps: int | None = None,
        num_workers: int = 0,
        timeout_s: float = 600.0,
        video: bool = True,
        env_factory: Callable[..., Any] | None = None,
    ) -> None:
        self.every_n_epochs, self.episodes, self.seed = every_n_epochs, episodes, seed
        self.aggregation, self.max_steps, self.num_workers = aggregation, max_steps, num_workers
        self.timeout_s, self.video, self.env_factory = timeout_s, video, env_factory
        self.last: dict[str, Any] | None = None
        self.history: list[dict[str, Any]] = []  # {epoch, success_rate, success_ci95, completed, errors} per evaluation
        self._env_checked = False

    def _factory(self, trainer: L.Trainer) -> Callable[..., Any] | None:
        if self.env_factory is not None:
            return self.env_factory
        dm = getattr(trainer, "datamodule", None)
        make = getattr(dm, "env_factory", None)
        return make() if callable(make) else None

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Before a fit trains anything, start the environment once: a simulator that cannot start stops the fit
        now with what configures it, instead of every rollout erroring later."""
        if stage != "fit" or trainer.global_rank != 0 or self._env_checked:
            return
        factory = self._factory(trainer)
        if factory is None:
            return
        dm = getattr(trainer, "datamodule", None)
        hint = dm.env_hint() if self.env_factory is None and hasattr(dm, "env_hint") else "it is the callback's env_factory"
        check_env(factory, f"{hint}; or remove callbacks.rollout.RolloutCallback from trainer.callbacks")
        self._env_checked = True

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or self.every_n_epochs <= 0:
            return
        if (trainer.current_epoch + 1) % self.every_n_epochs == 0 and trainer.current_epoch + 1 < (trainer.max_epochs or 0):
            self.evaluate(trainer, pl_module)

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.evaluate(trainer, pl_module, epoch=trainer.current_epoch - 1)  # the loop has counted the last epoch

    @rank_zero_only
    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule, epoch: int | None = None) -> dict[str, Any] | None:
        """Run the rollouts now; ``epoch``: the training epoch they follow (default: the current one)."""
        epoch = trainer.current_epoch if epoch is None else epoch
        factory = self._factory(trainer)
        if factory is None:
            rank_zero_warn("RolloutCallback: no environment (the data module has no env_factory); skipping rollouts")
            return None
        policy = pl_module.policy
        was_training = policy.training
        try:
            results, frames = run_episodes_parallel(
                policy, factory, episode_seeds(self.seed, self.episodes), self.aggregation, self.max_steps,
                self.num_workers, self.timeout_s, record_first=self.video,
                progress=f"rollouts after epoch {epoch} ({self.episodes} episodes)",
            )
        except Exception as e:  # noqa: BLE001 - rollouts must never end the training run
            rank_zero_warn(f"RolloutCallback: rollouts failed ({type(e).__name__}: {e}); training continues")
            self._log_metrics(trainer, {"rollout/errors": float(self.episodes), "rollout/completed": 0.0})
            return None
        finally:
            policy.train(was_training)
        summary = summarize(results)
        if summary["errors"]:
            rank_zero_warn(f"RolloutCallback: {summary['errors']} of {self.episodes} episodes failed: {summary['error_messages']}")
        # rates are over the episodes that ran to the end; with every episode errored there are none to log
        metrics = {"rollout/errors": float(summary["errors"]), "rollout/completed": float(summary["completed"])}
        if summary["completed"]:
            metrics.update({
                "rollout/success_rate": summary["success_rate"],
                "rollout/mean_return": summary["mean_return"],
                "rollout/mean_length": summary["mean_length"],
            })
            metrics.update({f"rollout/stage_{i}_success": v for i, v in enumerate(summary["stage_success"])})
            metrics.update({f"rollout/{k}": v for k, v in summary.items() if k.endswith("_success_rate") and k != "success_rate"})
        self._log_metrics(trainer, metrics)
        if frames and len(frames) > 1:
            try:
                self._log_video(trainer, frames)
            except Exception as e:  # noqa: BLE001 - a video is a nicety; losing the run for it is not
                rank_zero_warn(f"RolloutCallback: could not write or log the video ({type(e).__name__}: {e})")
        self.last = summary
        self.history.append({"epoch": epoch, **{k: summary[k] for k in
                                                                 ("success_rate", "success_ci95", "completed", "errors")}})
        return summary

    def _log_metrics(self, trainer: L.Trainer, metrics: dict[str, float]) -> None:
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=logger_step(trainer))

    def _log_video(self, trainer: L.Trainer, frames: list) -> None:
        logger = mlflow_logger(trainer)
        if logger is None:
            return
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"epoch_{trainer.current_epoch:03d}.mp4"
            written = write_video(path, frames)
            logger.experiment.log_artifact(logger.run_id, str(written), "rollouts")
