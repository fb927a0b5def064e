"""Checkpoints per MLflow run, best by minimum validation loss, marked in MLflow.

``RunCheckpoint`` writes to ``<root_dir>/<MLflow run id>/`` so runs never overwrite each other's files, stores
the run id inside each checkpoint (so ``--ckpt_path`` resumes the same run), and tags the run with the best
checkpoint (``best_checkpoint``: its artifact path, ``best_val_loss``, ``best_epoch``, ``best_checkpoint_local``)
so it can be found from the MLflow UI's overview, whose tag column cuts long names.

Every write is atomic (``mtil.checkpoints.AtomicCheckpointIO``), a ``run.json`` marks the run's directory as
soon as the fit starts (what ``--ckpt_path last`` goes by), and ``last.ckpt`` is rewritten at the end of every
training epoch and at the end of fit, after that epoch's metrics are in the logger, so that ``last`` is always
the newest state and a resume neither repeats nor misses a metric.

A fit stopped by SIGTERM (a scheduler's preemption, ``kill``) or Ctrl-C ends its MLflow run KILLED, not FAILED,
and says which epoch ``last.ckpt`` holds and how to go on; ``cli_main`` then exits 143 (SIGTERM) instead of
Lightning's 0, so a caller never takes a stopped fit for a finished one.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn
from lightning.pytorch.utilities.exceptions import SIGTERMException

from mtil.checkpoints import AtomicCheckpointIO, load_checkpoint, mark_dead_runs_killed, pid_alive, write_run_marker
from mtil.models import log_policy_model, logged_policy_model
from mtil.tracking import CKPT_RUN_KEY, checkpoint_artifact_dir, mlflow_logger


class RunCheckpoint(ModelCheckpoint):
    def __init__(
        self,
        root_dir: str = "checkpoints",
        monitor: str | None = "val/loss",
        mode: str = "min",
        save_top_k: int = 2,
        save_last: bool = True,
        filename: str = "epoch{epoch:03d}-step{step:06d}",
        every_n_epochs: int | None = None,
        dirpath: str | None = None,
    ) -> None:
        super().__init__(
            dirpath=dirpath, filename=filename, monitor=monitor, mode=mode, save_top_k=save_top_k, save_last=save_last,
            auto_insert_metric_name=False, every_n_epochs=every_n_epochs,
        )
        self.root_dir = root_dir
        self._last_written_step: int | None = None
        self.best_model_uri: str | None = None  # models:/<id> once the best checkpoint is logged as a model

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:  # the default: make it atomic and safe
            trainer.strategy.checkpoint_io = AtomicCheckpointIO()
        logger = mlflow_logger(trainer)
        if self.dirpath is None:
            run = logger.run_id if logger is not None else (trainer.logger.version if trainer.logger else "run")
            self.dirpath = os.path.join(self.root_dir, str(run))
        super().setup(trainer, pl_module, stage)
        if stage == TrainerFn.FITTING and hasattr(logger, "fitting"):
            logger.fitting = True  # MLflow steps = optimizer steps done, the `step` in the names written here
        if stage == TrainerFn.FITTING and trainer.is_global_zero:
            remove_stale_temporaries(Path(self.dirpath))
            mark_dead_runs_killed(self.root_dir, keep=logger.run_id if logger else None)  # runs killed before (SIGKILL) no longer show RUNNING
            write_run_marker(self.dirpath, logger.run_id if logger else str(Path(self.dirpath).name),
                             getattr(logger, "_run_name", None) if logger else None,
                             logger._tracking_uri if logger else None)

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        super().teardown(trainer, pl_module, stage)
        logger = mlflow_logger(trainer)
        if hasattr(logger, "fitting"):
            logger.fitting = False

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> dict[str, Any]:
        logger = mlflow_logger(trainer)
        if logger is not None:
            checkpoint[CKPT_RUN_KEY] = {
                "run_id": logger.run_id, "experiment_id": logger.experiment_id, "tracking_uri": logger._tracking_uri,
            }
        return super().on_save_checkpoint(trainer, pl_module, checkpoint)

    # Lightning writes last.ckpt only together with a top-k file; here it is written after every epoch instead.
    def _save_last_checkpoint(self, trainer: L.Trainer, monitor_candidates: dict[str, Any]) -> None:
        pass

    def _write_last(self, trainer: L.Trainer) -> None:
        if not self.save_last or trainer.fast_dev_run or trainer.sanity_checking or trainer.state.fn != TrainerFn.FITTING:
            return
        candidates = self._monitor_candidates(trainer)
        self.last_model_path = self.format_checkpoint_name(candidates, self.CHECKPOINT_NAME_LAST)
        self._save_checkpoint(trainer, self.last_model_path)
        self._last_written_step = trainer.global_step

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        self._tag_best(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._tag_best(trainer)
        if not trainer.sanity_checking and trainer.state.fn == TrainerFn.FITTING and not trainer.fast_dev_run:
            log_epoch_metrics_now(trainer)
            self._write_last(trainer)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, (SIGTERMException, KeyboardInterrupt)) or trainer.state.fn != TrainerFn.FITTING:
            return
        by = "SIGTERM" if isinstance(exception, SIGTERMException) else "Ctrl-C"
        logger = mlflow_logger(trainer)
        if logger is not None:
            logger.stopped_by = by
        if trainer.is_global_zero:
            last = self.last_model_path or os.path.join(self.dirpath or ".", "last.ckpt")
            print(stopped_message(by, trainer.current_epoch, trainer.global_step, last), file=sys.stderr, flush=True)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._last_written_step != trainer.global_step:  # stopped inside an epoch (max_steps, max_time)
            self._write_last(trainer)

    @rank_zero_only
    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """The best checkpoint as the run's MLflow model (``mtil.models``), when the logger logs models."""
        logger = mlflow_logger(trainer)
        if logger is None or not getattr(logger, "_log_model", False) or not self.best_model_path:
            return
        try:
            self.best_model_uri = logged_policy_model(logger.experiment, logger.run_id, self.best_model_path)
            if self.best_model_uri:
                return  # a resume that did not change the best checkpoint
            score = float(self.best_model_score) if self.best_model_score is not None else None
            step = best_step(self.best_model_path)
            uri = log_policy_model(logger.experiment, logger.experiment_id, logger.run_id, self.best_model_path, score,
                                   step if step is not None else trainer.global_step,
                                   getattr(logger, "registered_model_name", None))
            self.best_model_uri = uri
        except Exception as e:  # noqa: BLE001 - the checkpoints are uploaded and kept either way
            rank_zero_warn(f"could not log the best checkpoint as an MLflow model ({type(e).__name__}: {e}); "
                           f"it is at {self.best_model_path}")

    @rank_zero_only
    def _tag_best(self, trainer: L.Trainer) -> None:
        logger = mlflow_logger(trainer)
        if logger is None or not self.best_model_path or trainer.sanity_checking:
            return
        best = Path(self.best_model_path)
        client, run = logger.experiment, logger.run_id
        client.set_tag(run, "best_checkpoint", f"{checkpoint_artifact_dir(best)}/{best.name}")  # uploaded at the end of fit
        client.set_tag(run, "best_val_loss", f"{float(self.best_model_score):.6g}" if self.best_model_score is not None else "")
        epoch = best_epoch(best)
        if epoch is not None:
            client.set_tag(run, "best_epoch", str(epoch))
        client.set_tag(run, "best_checkpoint_local", str(best.resolve()))


def stopped_message(signal_name: str, epoch: int, step: int, last: str) -> str:
    """What a fit stopped by a signal tells its user: where it stopped, what ``last.ckpt`` holds, how to go on."""
    where = f"stopped by {signal_name} in epoch {epoch} (step {step})"
    if not Path(last).is_file():
        return f"{where}: no epoch had finished, so there is no last.ckpt; the same command starts the fit again"
    held = load_checkpoint(last)
    return (f"{where}: {last} holds the end of epoch {held['epoch']} (step {held['global_step']}); the same command "
            f"with --ckpt_path last goes on from there")


def best_epoch(path: str | Path) -> int | None:
    """The epoch a checkpoint's name records (``epoch042-step000123.ckpt`` -> 42), if it does."""
    m = re.search(r"epoch(\d+)", Path(path).name)
    return int(m.group(1)) if m else None


def best_step(path: str | Path) -> int | None:
    """The optimizer step a checkpoint's name records (``epoch042-step000123.ckpt`` -> 123), if it does."""
    m = re.search(r"step(\d+)", Path(path).name)
    return int(m.group(1)) if m else None


def remove_stale_temporaries(run_dir: Path) -> None:
    """Temporary checkpoint files left by a process that was killed while writing (``.NAME.tmp-PID``)."""
    for tmp in run_dir.glob(".*.tmp-*"):
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            tmp.unlink(missing_ok=True)


def log_epoch_metrics_now(trainer: L.Trainer) -> None:
    """Send the training epoch's aggregated metrics to the loggers now, before last.ckpt records the epoch as done.

    Lightning logs them only after every ``on_train_epoch_end`` hook, so a kill between the checkpoint and that
    point would lose them for good (the resumed run starts at the next epoch). Only loggers that keep one value
    per (key, step) (``MTILMLFlowLogger``) get them early; Lightning sends them again at the usual point. The
    values and the step are the ones Lightning's fit loop logs there (its logger connector's epoch metrics, at
    the last optimizer step of the epoch).
    """
    loggers = [lg for lg in trainer.loggers if getattr(lg, "keeps_one_value_per_step", False)]
    if not loggers:
        return
    metrics = dict(trainer._logger_connector.metrics["log"])
    if not metrics:
        return
    metrics.setdefault("epoch", trainer.current_epoch)
    step = trainer.fit_loop.epoch_loop._batches_that_stepped - 1
    for logger in loggers:
        logger.log_metrics(metrics, step=step)
