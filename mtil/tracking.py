"""MLflow as the default experiment tracker: an embedded SQLite store in the working directory, no server.

``MLFLOW_TRACKING_URI`` (or the logger's ``tracking_uri``) points runs at a tracking server instead.
Open the embedded store with ``mlflow ui --backend-store-uri sqlite:///mlflow.db``.
"""

from __future__ import annotations

import os
from typing import Literal

import lightning as L
from lightning.pytorch.loggers import MLFlowLogger

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
# key of the checkpoint entry that records the MLflow run which wrote it ({run_id, experiment_id, tracking_uri})
CKPT_RUN_KEY = "mtil_mlflow"


def resolve_tracking_uri(explicit: str | None = None) -> str:
    """The explicit URI, else $MLFLOW_TRACKING_URI, else ./mlflow.db; relative SQLite paths are made absolute
    (MLflow caches stores by URI, so a relative one would follow whichever directory opened it first)."""
    uri = explicit or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        uri = prefix + os.path.abspath(uri[len(prefix):])
    return uri


def mlflow_logger(trainer: L.Trainer) -> MLFlowLogger | None:
    """The trainer's MLflow logger, if it has one."""
    return next((lg for lg in trainer.loggers if isinstance(lg, MLFlowLogger)), None)


class MTILMLFlowLogger(MLFlowLogger):
    """Lightning's MLflow logger with this project's defaults.

    Args:
        experiment_name: MLflow experiment.
        run_name: MLflow run name (default: MLflow's generated name).
        tracking_uri: None means $MLFLOW_TRACKING_URI, else the embedded ``sqlite:///mlflow.db``.
        log_model: ``all`` uploads every checkpoint as it is written (so the best one is in MLflow while training).
        run_id: continue this run instead of starting one (set by ``--ckpt_path`` on resume).
        tags: extra run tags.
    """

    def __init__(
        self,
        experiment_name: str = "mtil",
        run_name: str | None = None,
        tracking_uri: str | None = None,
        log_model: Literal[True, False, "all"] = "all",
        run_id: str | None = None,
        tags: dict[str, str] | None = None,
        artifact_location: str | None = None,
    ) -> None:
        super().__init__(
            experiment_name=experiment_name, run_name=run_name, tracking_uri=resolve_tracking_uri(tracking_uri),
            log_model=log_model, run_id=run_id, tags=tags, artifact_location=artifact_location,
        )

    @property
    def tracking_uri(self) -> str:
        return self._tracking_uri
