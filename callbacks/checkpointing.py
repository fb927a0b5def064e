"""Checkpoints per MLflow run, best by minimum validation loss, marked in MLflow.

``RunCheckpoint`` writes to ``<root_dir>/<MLflow run id>/`` so runs never overwrite each other's files, stores
the run id inside each checkpoint (so ``--ckpt_path`` resumes the same run), and tags the run with the best
checkpoint (``mtil.best_checkpoint``, ``mtil.best_val_loss``) so it can be found from the MLflow UI.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities import rank_zero_only

from mtil.tracking import CKPT_RUN_KEY, mlflow_logger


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

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self.dirpath is None:
            logger = mlflow_logger(trainer)
            run = logger.run_id if logger is not None else (trainer.logger.version if trainer.logger else "run")
            self.dirpath = os.path.join(self.root_dir, str(run))
        super().setup(trainer, pl_module, stage)

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> dict[str, Any]:
        logger = mlflow_logger(trainer)
        if logger is not None:
            checkpoint[CKPT_RUN_KEY] = {
                "run_id": logger.run_id, "experiment_id": logger.experiment_id, "tracking_uri": logger._tracking_uri,
            }
        return super().on_save_checkpoint(trainer, pl_module, checkpoint)

    # ModelCheckpoint saves at the end of validation or of the training epoch, depending on the val schedule.
    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        self._tag_best(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._tag_best(trainer)

    @rank_zero_only
    def _tag_best(self, trainer: L.Trainer) -> None:
        logger = mlflow_logger(trainer)
        if logger is None or not self.best_model_path or trainer.sanity_checking:
            return
        best = Path(self.best_model_path)
        client, run = logger.experiment, logger.run_id
        client.set_tag(run, "mtil.best_checkpoint", f"{best.stem}/{best.name}")  # artifact path (log_model="all")
        client.set_tag(run, "mtil.best_checkpoint_local", str(best.resolve()))
        if self.best_model_score is not None:
            client.set_tag(run, "mtil.best_val_loss", f"{float(self.best_model_score):.6g}")
