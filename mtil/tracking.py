"""MLflow as the default experiment tracker: an embedded SQLite store in the working directory, no server.

``MLFLOW_TRACKING_URI`` (or the logger's ``tracking_uri``) points runs at a tracking server instead.
Open the embedded store with ``mlflow ui --backend-store-uri sqlite:///mlflow.db``.

``MTILMLFlowLogger`` adds what a resumable service needs on top of Lightning's logger: the store is created
once under a file lock before anything uses it, so fits started together do not race (an older-schema store
stops with the command that upgrades it); run names
come from the config and the time (``run_name_for``), never from the seeded ``random``; checkpoints are uploaded
under ``checkpoints/`` when the fit ends (the best two and ``last`` by default, every one as it is written with
``log_model: all``); a resumed run keeps one value per (metric, step), so
its history equals an uninterrupted run's; while fitting, a metric's MLflow step is the number of optimizer steps
done when it was measured (Lightning hands loggers the 0-based index of the last batch trained), the number the
checkpoint names carry (``epoch067-step000804.ckpt`` and its ``val/loss`` both at step 804); a changed hyper-parameter on resume is recorded as a tag instead of
being refused by MLflow halfway; and a failed resume leaves a FINISHED run FINISHED.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shlex
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import lightning as L
from lightning.pytorch.loggers import MLFlowLogger

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
# key of the checkpoint entry that records the MLflow run which wrote it ({run_id, experiment_id, tracking_uri})
CKPT_RUN_KEY = "mtil_mlflow"
# metrics whose values depend on the machine's speed: allowed to differ between an attempt and its resume
TIMING_MARKS = ("per_sec", "seconds", "time/", "_time", "system/")  # system/: MLflow's CPU/memory sampler


def is_timing(key: str) -> bool:
    return any(mark in key for mark in TIMING_MARKS)


def resolve_tracking_uri(explicit: str | None = None) -> str:
    """The explicit URI, else $MLFLOW_TRACKING_URI, else ./mlflow.db; relative SQLite paths are made absolute
    (MLflow caches stores by URI, so a relative one would follow whichever directory opened it first)."""
    uri = explicit or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        uri = prefix + os.path.abspath(uri[len(prefix):])
    return uri


def prepare_store(uri: str) -> None:
    """Create an embedded SQLite store once, under a lock beside it, so that two processes starting on a fresh
    directory do not both try to create its tables; a store of an older schema stops with the one command that
    upgrades it. Servers and other stores are left alone."""
    prefix = "sqlite:///"
    if not uri.startswith(prefix):
        return
    from filelock import FileLock
    import mlflow

    db = uri[len(prefix):]
    os.makedirs(os.path.dirname(db) or ".", exist_ok=True)
    with FileLock(db + ".lock", timeout=120):
        try:
            mlflow.MlflowClient(uri).search_experiments(max_results=1)
        except Exception as e:  # noqa: BLE001 - MLflow raises many types for a bad store
            text = str(e)
            if "out-of-date database schema" in text:
                # an upgrade cannot be undone, so it is the user's call (MLflow's own policy), made once
                raise RuntimeError(f"MLflow store {db} was made by an older MLflow; back it up, then upgrade it once "
                                   f"with: mlflow db upgrade {uri}") from e
            raise RuntimeError(f"MLflow store {db}: cannot be opened or created ({type(e).__name__}: {text.splitlines()[0][:200] if text else ''})") from e


def run_name_for(stem: str = "mtil") -> str:
    """``<config stem>-<YYYYmmdd-HHMMSS>-<4 hex>``: what ran and when, distinct for runs started in the same second.
    Never from Python's ``random``, which ``seed_everything`` seeds (MLflow's own names would repeat)."""
    return f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


def ui_hint(uri: str, experiment_id: str | None, run_id: str | None) -> str:
    """How to open a run: the ``mlflow ui`` command for an embedded store, the server's address otherwise; the
    page in MLflow 3's *Model training* view (its UI opens in the GenAI view unless the address asks)."""
    page = f"#/experiments/{experiment_id}/runs/{run_id}?workflowType=machine_learning" if experiment_id and run_id else ""
    if uri.startswith("sqlite:///"):
        return f"mlflow ui --backend-store-uri {shlex.quote(uri)}, then http://127.0.0.1:5000/{page}"
    return f"{uri.rstrip('/')}/{page}"


def mark_training_experiment(client: Any, experiment_id: str) -> None:
    """Tag an experiment as model training, so that MLflow 3's UI opens it in its *Model training* view (runs,
    metrics, charts) and not in the GenAI view, where runs are listed as "Evaluations". A kind already set stays."""
    key = "mlflow.experimentKind"
    if key not in client.get_experiment(experiment_id).tags:
        client.set_experiment_tag(experiment_id, key, "custom_model_development")


def logger_step(trainer: L.Trainer) -> int:
    """The step to give ``Logger.log_metrics`` now, in Lightning's own convention: while fitting, the index of the
    last batch trained (one less than ``global_step``, the optimizer steps done); otherwise ``global_step``. Callbacks
    that log by hand use it, so that their metrics line up with Lightning's in every logger."""
    from lightning.pytorch.trainer.states import TrainerFn

    fitting = getattr(getattr(trainer, "state", None), "fn", None) == TrainerFn.FITTING
    return trainer.global_step - 1 if fitting else trainer.global_step


def mlflow_logger(trainer: L.Trainer) -> MLFlowLogger | None:
    """The trainer's MLflow logger, if it has one."""
    return next((lg for lg in trainer.loggers if isinstance(lg, MLFlowLogger)), None)


class MTILMLFlowLogger(MLFlowLogger):
    """Lightning's MLflow logger with this project's defaults.

    Args:
        experiment_name: MLflow experiment.
        run_name: MLflow run name (default: ``run_name_for``; ``python -m mtil fit`` uses the config's name).
        tracking_uri: None means $MLFLOW_TRACKING_URI, else the embedded ``sqlite:///mlflow.db``.
        log_model: True uploads the checkpoints the run keeps (the best two and ``last``) when the fit ends; ``all``
            every checkpoint as it is written (hundreds of MB per epoch for an image policy); False none.
        run_id: continue this run instead of starting one (set by ``--ckpt_path`` on resume).
        tags: extra run tags.
        registered_model_name: also register the best policy (``mtil.models``) as a new version of this model
            in the Model registry (the tracking store's, or ``$MLFLOW_REGISTRY_URI``); None: log it, do not register.
    """

    def __init__(
        self,
        experiment_name: str = "mtil",
        run_name: str | None = None,
        tracking_uri: str | None = None,
        log_model: Literal[True, False, "all"] = True,
        run_id: str | None = None,
        tags: dict[str, str] | None = None,
        artifact_location: str | None = None,
        registered_model_name: str | None = None,
    ) -> None:
        uri = resolve_tracking_uri(tracking_uri)
        prepare_store(uri)
        super().__init__(
            experiment_name=experiment_name, run_name=run_name or (None if run_id else run_name_for()),
            tracking_uri=uri, log_model=log_model, run_id=run_id, tags=tags, artifact_location=artifact_location,
        )
        self.resumed = run_id is not None
        self.registered_model_name = registered_model_name
        self.keeps_one_value_per_step = True  # the checkpoint callback may send epoch metrics early (see there)
        self._seen: dict[tuple[str, int], float] | None = None  # (key, step) -> value already in the run
        self._status_before: str | None = None
        self.fitting = False  # set by RunCheckpoint while a fit runs: steps are then shifted to optimizer steps done
        self.stopped_by: str | None = None  # set by RunCheckpoint when a signal stops the fit: the run ends KILLED

    @property
    def tracking_uri(self) -> str:
        return self._tracking_uri

    # -------------------------------------------------------------------------------------------- metrics
    def _history(self) -> dict[tuple[str, int], float]:
        if self._seen is None:
            self._seen = {}
            if self.resumed:
                client = self.experiment
                for key in client.get_run(self.run_id).data.metrics:
                    for m in client.get_metric_history(self.run_id, key):
                        self._seen.setdefault((m.key, int(m.step)), float(m.value))
        return self._seen

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """One value per (key, step): a value the run already holds (logged before an interruption, or twice by
        the checkpoint callback) is not logged again. A resumed value that differs from the stored one is
        reported, except for timing metrics. While fitting, ``step`` (Lightning's 0-based index of the last batch
        trained) is stored + 1: the optimizer steps done, as in the checkpoint names."""
        seen, at = self._history(), int(step or 0) + (1 if self.fitting else 0)
        fresh: dict[str, float] = {}
        for key, value in metrics.items():
            value = float(value.item()) if hasattr(value, "item") else value
            old = seen.get((key, at))
            if old is None:
                fresh[key] = value
                if isinstance(value, (int, float)):
                    seen[(key, at)] = float(value)
            elif isinstance(value, (int, float)) and not is_timing(key) and not _same(old, float(value)):
                warnings.warn(f"MLflow run {self.run_id}: {key} at step {at} was {old} before the resume and is {value} "
                              "now; the first value is kept (the resume is not exact)", stacklevel=2)
        if fresh:
            super().log_metrics(fresh, at)

    # ------------------------------------------------------------------------------------ hyper-parameters
    def log_hyperparams(self, params: Any) -> None:
        """On a resumed run, parameters it already holds are left as they are; changed values are recorded in the
        tag ``mtil.resume_changed_params`` ({key: [old, new]}) and printed, new keys are added."""
        if not self.resumed:
            return super().log_hyperparams(params)
        from lightning.fabric.utilities.logger import _convert_params, _flatten_dict

        flat = _flatten_dict(_convert_params(params))
        run = self.experiment.get_run(self.run_id)
        have = run.data.params
        changed = {k: [have[k], str(v)[:250]] for k, v in flat.items() if k in have and have[k] != str(v)[:250]}
        new = {k: v for k, v in flat.items() if k not in have}
        if changed:
            tag = "mtil.resume_changed_params"
            previous = run.data.tags.get(tag)
            merged = {**(json.loads(previous) if previous else {}), **changed}
            self.experiment.set_tag(self.run_id, tag, json.dumps(merged)[:5000])
            shown = ", ".join(f"{k}: {a} -> {b}" for k, (a, b) in list(changed.items())[:5])
            print(f"resumed run {self.run_id}: changed parameters {shown} (recorded in tag {tag}; "
                  "the run's parameters keep their first values)")
        if new:
            super().log_hyperparams(new)

    # ----------------------------------------------------------------------------------------- checkpoints
    def _scan_and_log_checkpoints(self, checkpoint_callback: Any) -> None:
        """Upload the checkpoints not uploaded yet (or rewritten since) under ``checkpoints/<name>/``, apart from
        the run's config, statistics and videos at the top of the artifact tree."""
        from lightning.pytorch.loggers.utilities import _scan_checkpoints

        for written, path, _score, _tag in _scan_checkpoints(checkpoint_callback, self._logged_model_time):
            self.experiment.log_artifact(self._run_id, path, checkpoint_artifact_dir(path))
            self._logged_model_time[path] = written

    # ---------------------------------------------------------------------------------------------- status
    def remember_status(self) -> None:
        """Called before a resume sets the run to RUNNING: the status to go back to if the resume fails."""
        if self.resumed and self._status_before is None:
            self._status_before = self.experiment.get_run(self.run_id).info.status

    def finalize(self, status: str = "success") -> None:
        if status != "success" and self.resumed and self._initialized and self._status_before is None:
            self.remember_status()  # failed before the resume set the run RUNNING: its status is still the old one
        if status != "success" and self.resumed and self._status_before == "FINISHED" and self._initialized:
            if self._checkpoint_callback:
                self._scan_and_log_checkpoints(self._checkpoint_callback)
            self.experiment.set_tag(self.run_id, "mtil.resume_failed", "a resume of this finished run failed; "
                                    "the checkpoints it wrote are kept")
            self.experiment.set_terminated(self.run_id, "FINISHED")
            return
        if status == "failed" and self.stopped_by:
            status = "KILLED"  # stopped on request (SIGTERM, Ctrl-C), as `mtil runs` marks a SIGKILLed run
        super().finalize(status)


def checkpoint_artifact_dir(path: str | Path) -> str:
    """Where a checkpoint file goes in its run's artifacts."""
    return f"checkpoints/{Path(path).stem}"


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))
