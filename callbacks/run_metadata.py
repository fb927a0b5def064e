"""What every MLflow run records besides metrics: the resolved config, normalisation statistics, versions, commit,
the training data as an MLflow dataset input, and MLflow's system metrics (CPU, memory, GPU; ``system/*``).

System metrics are on by default (MLflow's own default is off): ``MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING=false``
turns them off, ``MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL`` sets the seconds between samples (10).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.cli import SaveConfigCallback

from mtil.tracking import mark_training_experiment, mlflow_logger

ACTIVE_TAG = "active_seconds"
PACKAGES = ("mtil", "torch", "lightning", "torchmetrics", "mlflow", "timm", "numpy", "h5py", "gymnasium", "mujoco", "robosuite", "mamba-ssm")
MAX_PARAM_LEN = 500


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def git_commit() -> str | None:
    try:
        root = Path(__file__).resolve().parent.parent
        res = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return res.stdout.strip() or None if res.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def flatten(d: Any, prefix: str = "") -> dict[str, str]:
    """Nested config -> {"a.b.c": str}; ``init_args`` levels are left out of the names (``model.lr``, as the
    command line writes it, not ``model.init_args.lr``)."""
    if isinstance(d, dict):
        out: dict[str, str] = {}
        for k, v in d.items():
            out.update(flatten(v, prefix if k == "init_args" else f"{prefix}{k}."))
        return out
    return {prefix[:-1]: str(d)[:MAX_PARAM_LEN]}


class MLflowSaveConfig(SaveConfigCallback):
    """LightningCLI's config callback, writing to the MLflow run instead of a local file.

    A resumed run already holds its parameters (MLflow parameters are immutable), so on resume the config is
    added as ``config_resume_<n>.yaml`` and the parameters are left as they were.
    """

    def save_config(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        logger = mlflow_logger(trainer)
        if logger is None:
            return
        client, run_id = logger.experiment, logger.run_id
        mark_training_experiment(client, logger.experiment_id)
        text = self.parser.dump(self.config, skip_none=False)
        resumed = bool(client.get_run(run_id).data.params)
        if resumed:
            n = sum(a.path.startswith("config_resume") for a in client.list_artifacts(run_id)) + 1
            client.log_text(run_id, text, f"config_resume_{n}.yaml")
            if hasattr(logger, "remember_status"):
                logger.remember_status()  # a failed resume of a FINISHED run leaves it FINISHED
            client.update_run(run_id, status="RUNNING")
        else:
            client.log_text(run_id, text, "config.yaml")
            cfg = self.config.as_dict()
            params = flatten({k: cfg[k] for k in ("model", "data", "trainer", "checkpoint") if k in cfg})
            items = list(params.items())
            for i in range(0, len(items), 100):
                logger.log_hyperparams(dict(items[i : i + 100]))
        client.log_dict(run_id, package_versions(), "environment.json")
        commit = git_commit()
        if commit:
            client.set_tag(run_id, "mlflow.source.git.commit", commit)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        logger = mlflow_logger(trainer)
        policy = getattr(pl_module, "policy", None)
        if logger is None or trainer.global_rank != 0:
            return
        if policy is not None:
            logger.experiment.log_text(logger.run_id, json.dumps(policy.normalizer.stats(), indent=1), "normalization.json")
        dm = getattr(trainer, "datamodule", None)
        if dm is not None:
            log_dataset_input(logger, dm)
        self._monitor = start_system_metrics(logger)
        self._active_before = float(logger.experiment.get_run(logger.run_id).data.tags.get(ACTIVE_TAG) or 0.0)
        self._active_since = time.monotonic()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._record_active_time(trainer)

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._record_active_time(trainer)
        self._stop_monitor()

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        self._record_active_time(trainer)
        self._stop_monitor()

    def _record_active_time(self, trainer: L.Trainer) -> None:
        """Tag ``active_seconds``: the seconds this run has spent fitting, summed over its attempts (up to the last
        epoch of an attempt that was killed). MLflow's Duration runs from the first start to the last end, so it
        also counts the time between a kill and its resume."""
        logger = mlflow_logger(trainer)
        since = getattr(self, "_active_since", None)
        if logger is None or since is None or trainer.global_rank != 0:
            return
        try:
            logger.experiment.set_tag(logger.run_id, ACTIVE_TAG, f"{self._active_before + time.monotonic() - since:.0f}")
        except Exception:  # noqa: BLE001 - a bookkeeping tag must never fail the run
            pass

    def _stop_monitor(self) -> None:
        monitor = getattr(self, "_monitor", None)
        if monitor is not None:
            self._monitor = None
            try:
                monitor.finish()
            except Exception:  # noqa: BLE001 - a sampler must never fail the run
                pass


def data_source(dm: Any) -> str:
    """Where a data module reads from: its directory or file, else its class."""
    for attr in ("data_dir", "path", "url"):
        value = getattr(dm, attr, None)
        if value:
            return str(Path(value).resolve()) if not str(value).startswith(("http://", "https://", "s3://")) else str(value)
    return type(dm).__name__


def data_digest(source: str) -> str:
    """A digest of what the source holds (file names and sizes), so runs on different data show different ones."""
    h = hashlib.sha1(source.encode())
    path = Path(source)
    files = sorted(p for p in path.rglob("*") if p.is_file() and "feature_cache" not in p.parts) if path.is_dir() else [path]
    for f in files:
        if f.is_file():
            h.update(f"{f.relative_to(path) if path.is_dir() else f.name}:{f.stat().st_size}".encode())
    return h.hexdigest()[:16]


def log_dataset_input(logger: Any, dm: Any) -> None:
    """The training data as the run's MLflow dataset input (source, digest, trajectory counts)."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    source = data_source(dm)
    counts = {k: len(ds) for k, ds in (("train", getattr(dm, "train_set", None)), ("val", getattr(dm, "val_set", None)))
              if ds is not None and hasattr(ds, "__len__")}
    dataset = Dataset(name=f"{type(dm).__name__}:{Path(source).name}", digest=data_digest(source), source_type="local"
                      if Path(source).exists() else "code", source=json.dumps({"uri": source}),
                      profile=json.dumps({"trajectories": counts}))
    try:
        logger.experiment.log_inputs(logger.run_id, datasets=[DatasetInput(dataset, [InputTag("mlflow.data.context", "training")])])
    except Exception as e:  # noqa: BLE001 - the record of the data is a nicety; the run goes on
        print(f"warning: could not log the dataset input to MLflow ({type(e).__name__}: {e})")


def start_system_metrics(logger: Any) -> Any:
    """MLflow's system-metrics sampler on the run, unless turned off; None when off or unavailable."""
    if os.environ.get("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "true").lower() in ("false", "0", "no"):
        return None
    try:
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        interval = float(os.environ.get("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "10"))
        resumed = bool(getattr(logger, "resumed", False))
        monitor = SystemMetricsMonitor(logger.run_id, sampling_interval=interval, resume_logging=resumed,
                                       tracking_uri=logger._tracking_uri)
        monitor.start()
        return monitor
    except Exception as e:  # noqa: BLE001 - e.g. psutil missing: the run goes on without them
        print(f"warning: no system metrics ({type(e).__name__}: {e})")
        return None
