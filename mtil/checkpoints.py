"""Checkpoints: written atomically, loaded without running code, found for ``--ckpt_path`` (a file, ``last``, an
MLflow run id).

A checkpoint is plain data: tensors, numbers, strings, lists, tuples and dicts. It is always read with
``torch.load(weights_only=True)``, so a crafted file cannot run code when it is loaded; the only classes allowed
besides are this project's two config dataclasses (checkpoints written before configs were stored as dicts).
Writes go to a temporary file in the target's own directory, are flushed and fsynced, then renamed over the
target, so a kill or a full disk leaves either the old file or the new one, never part of one — whatever
``TMPDIR`` is.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import shutil
import socket
import time
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.cloud_io import get_filesystem
from lightning.pytorch.plugins.io import TorchCheckpointIO
from torch import nn

from mtil.files import write_json, write_torch
from mtil.nn.backbone import BackboneConfig
from mtil.nn.encoders import EncoderConfig
from mtil.tracking import CKPT_RUN_KEY, checkpoint_artifact_dir, resolve_tracking_uri

RUN_ID_RE = re.compile(r"^[0-9a-f]{32}$")
SAFE_CLASSES = [BackboneConfig, EncoderConfig]
RUN_MARKER = "run.json"  # written in <root_dir>/<run>/ when a fit starts: what `--ckpt_path last` looks for


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint on the CPU with ``weights_only=True``; a file that needs arbitrary code is refused."""
    path = Path(path)
    try:
        with torch.serialization.safe_globals(SAFE_CLASSES):
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as e:
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        what = f"it names {found.group(1)}, which is not on the allow-list" if found else first_line(e)
        raise ValueError(
            f"{path}: refused: loading it would run code ({what}). Checkpoints written by this project hold only "
            "plain data; this one was made elsewhere or was tampered with."
        ) from e
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {first_line(e)})") from e


def first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0][:300] if text else type(e).__name__


def plain(value: Any) -> Any:
    """``value`` with dataclasses turned into dicts (recursively), so that it loads with ``weights_only=True``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v) for v in value)
    if isinstance(value, Path):
        return str(value)
    return value


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint I/O with atomic local writes and ``weights_only`` reads (remote URLs: Lightning's own)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        if "://" in str(path) and not str(path).startswith("file://"):
            return super().save_checkpoint(checkpoint, path, storage_options)
        write_torch(str(path).removeprefix("file://"), checkpoint)

    def load_checkpoint(self, path: Any, map_location: Any = None, weights_only: bool | None = None) -> dict[str, Any]:
        if "://" in str(path) and not str(path).startswith("file://"):
            fs = get_filesystem(path)
            if not fs.exists(path):
                raise FileNotFoundError(f"Checkpoint file not found: {path}")
            return super().load_checkpoint(path, map_location, weights_only=True)
        return load_checkpoint(str(path).removeprefix("file://"))


def write_run_marker(run_dir: str | Path, run_id: str, run_name: str | None, tracking_uri: str | None = None) -> None:
    """Record that a fit started in ``run_dir`` (so ``last`` finds it even before its first checkpoint, and a run
    whose process died can be told from one that is running)."""
    marker = {"run_id": run_id, "run_name": run_name, "started": time.time(), "pid": os.getpid(), "host": socket.gethostname(),
              "tracking_uri": tracking_uri}
    write_json(Path(run_dir) / RUN_MARKER, marker)


def run_started(run_dir: Path) -> float:
    """When the fit in ``run_dir`` started: its marker, else (older runs) its last.ckpt's time."""
    try:
        return float(json.loads((run_dir / RUN_MARKER).read_text())["started"])
    except (OSError, ValueError, KeyError):
        last = run_dir / "last.ckpt"
        return last.stat().st_mtime if last.is_file() else float("-inf")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def process_alive(marker: dict[str, Any]) -> bool:
    """Whether the fit that wrote a run marker is still running (only knowable on the same machine)."""
    try:
        return marker.get("host") == socket.gethostname() and pid_alive(int(marker["pid"]))
    except (ValueError, KeyError, TypeError):
        return False


def newest_run(root: Path) -> Path:
    """``--ckpt_path last``: the last.ckpt of the most recently started run under ``root``; if that run has none
    yet (killed before its first checkpoint, or still at its first epoch), stop and say so."""
    runs = [d for d in root.glob("*") if d.is_dir() and ((d / RUN_MARKER).is_file() or (d / "last.ckpt").is_file())]
    if not runs:
        raise FileNotFoundError(
            f"--ckpt_path last: no run under {root} (checkpoint.root_dir={str(root)!r}); train first or give a file"
        )
    newest = max(runs, key=run_started)
    last = newest / "last.ckpt"
    if last.is_file():
        return last
    marker = read_marker(newest)
    alive = process_alive(marker)
    state = "is still running" if alive else "was stopped"
    if not alive and marker.get("run_id"):
        mark_killed(marker["run_id"], marker.get("tracking_uri"), last_written(newest))
    older = sorted((d for d in runs if d is not newest and (d / "last.ckpt").is_file()), key=run_started)
    hint = f"; to resume the run before it, give --ckpt_path {older[-1].name}" if older else ""
    raise FileNotFoundError(
        f"--ckpt_path last: the newest run under {root}, {newest.name} ({marker.get('run_name') or 'unnamed'}), "
        f"{state} before writing its first checkpoint, so there is nothing to resume{hint}"
    )


def mark_killed(run_id: str, tracking_uri: str | None = None, ended: float | None = None) -> bool:
    """A run whose process is gone while MLflow still shows it RUNNING (SIGKILL, power loss) is set KILLED, ending
    at ``ended`` (seconds since the epoch; e.g. when its directory was last written) or now. True when changed."""
    try:
        import mlflow

        client = mlflow.MlflowClient(resolve_tracking_uri(tracking_uri))
        if client.get_run(run_id).info.status == "RUNNING":
            client.set_terminated(run_id, "KILLED", end_time=int(ended * 1000) if ended else None)
            return True
    except Exception:  # noqa: BLE001 - best effort: what the caller does next matters more
        pass
    return False


def read_marker(run_dir: Path) -> dict[str, Any]:
    try:
        return dict(json.loads((run_dir / RUN_MARKER).read_text()))
    except (OSError, ValueError, TypeError):
        return {}


def run_dirs(root: Path) -> list[Path]:
    """Run directories under ``root``: ``root`` itself, its children and grandchildren that hold a run marker or a
    last.ckpt (``checkpoints/`` holds one folder per config, each one folder per run)."""
    found = []
    for d in [root, *root.glob("*"), *root.glob("*/*")]:
        if d.is_dir() and ((d / RUN_MARKER).is_file() or (d / "last.ckpt").is_file()):
            found.append(d)
    return found


def last_written(run_dir: Path) -> float:
    """When anything in a run's directory was last written (its marker or a checkpoint)."""
    return max((f.stat().st_mtime for f in run_dir.iterdir() if f.is_file()), default=time.time())


def mark_dead_runs_killed(root: str | Path, keep: str | None = None) -> list[str]:
    """Set KILLED every run under ``root`` (but ``keep``, the run being resumed) that MLflow shows RUNNING while
    the process that ran it on this host is gone, ending when its directory was last written (so its Duration
    is the time it ran). Called when a fit starts and by ``python -m mtil runs``. The ids it changed."""
    changed = []
    for d in run_dirs(Path(root)):
        marker = read_marker(d)
        rid = marker.get("run_id")
        if rid and rid != keep and marker.get("host") == socket.gethostname() and not process_alive(marker):
            if mark_killed(rid, marker.get("tracking_uri"), last_written(d)):
                changed.append(rid)
    return changed


def resolve_ckpt_path(value: str, root_dir: str | Path) -> Path:
    """``value`` as a file; an MLflow model folder (``mtil.models``) = its policy checkpoint; ``models:/...`` or
    ``runs:/...`` = that, fetched under ``root_dir/_models/``; ``last`` = the newest run's last.ckpt under
    ``root_dir`` (see ``newest_run``); a run id = that run's last.ckpt, downloaded from MLflow when it is not on
    this disk."""
    root = Path(root_dir)
    path = Path(value)
    if path.is_file():
        return path
    if path.is_dir() and (path / "MLmodel").is_file():
        return model_dir_checkpoint(path)
    if value.startswith(("models:/", "runs:/")):
        import mlflow

        dst = root / "_models" / re.sub(r"[^\w.-]+", "_", value.split(":/", 1)[1]).strip("_")
        try:
            got = Path(mlflow.artifacts.download_artifacts(artifact_uri=value, dst_path=str(dst),
                                                           tracking_uri=resolve_tracking_uri()))
        except Exception as e:  # noqa: BLE001
            raise FileNotFoundError(f"--ckpt_path {value}: cannot fetch it from {resolve_tracking_uri()} ({first_line(e)})") from e
        return got if got.is_file() else model_dir_checkpoint(got)
    if value == "last":
        return newest_run(root)
    if RUN_ID_RE.match(value):
        local = root / value / "last.ckpt"
        if local.is_file():
            return local
        import mlflow

        artifact = f"{checkpoint_artifact_dir('last.ckpt')}/last.ckpt"  # where the logger uploads it
        try:
            got = Path(mlflow.artifacts.download_artifacts(
                run_id=value, artifact_path=artifact, dst_path=str(root / value / "_download"),
                tracking_uri=resolve_tracking_uri(),
            ))
        except Exception as e:  # noqa: BLE001
            raise FileNotFoundError(f"--ckpt_path {value}: MLflow run has no artifact {artifact} at {resolve_tracking_uri()} "
                                    f"({first_line(e)}; checkpoints are uploaded when a fit ends, or as written with "
                                    "log_model: all)") from e
        load_checkpoint(got)  # refuse a file that cannot load safely before it takes the checkpoint's place
        shutil.move(str(got), local)
        return local
    raise FileNotFoundError(f"--ckpt_path {value!r}: no such file, and not 'last', an MLflow run id, a model folder or "
                            "a models:/ or runs:/ URI")


def model_dir_checkpoint(model_dir: Path) -> Path:
    """The checkpoint inside an MLflow model folder written by ``mtil.models`` (flavor ``mtil`` in ``MLmodel``)."""
    import yaml

    try:
        flavor = yaml.safe_load((model_dir / "MLmodel").read_text())["flavors"]["mtil"]
        path = model_dir / flavor["policy"]
    except (OSError, KeyError, TypeError, yaml.YAMLError) as e:
        raise FileNotFoundError(f"{model_dir}: not an MTIL model folder (no 'mtil' flavor in its MLmodel: {e!r})") from e
    if not path.is_file():
        raise FileNotFoundError(f"{model_dir}: its MLmodel names {flavor['policy']}, which is not there")
    return path


def run_info(path: str | Path) -> dict[str, Any]:
    """The MLflow run a checkpoint was written by ({run_id, experiment_id, tracking_uri}), if any."""
    return dict(load_checkpoint(path).get(CKPT_RUN_KEY) or {})


def run_id_of(path: str | Path) -> str | None:
    return run_info(path).get("run_id")


def check_compatible(path: str | Path, model: nn.Module) -> None:
    """Raise a ValueError naming the file, the keys and the shapes when a checkpoint does not fit ``model``."""
    ckpt = load_checkpoint(path)
    if "state_dict" not in ckpt:
        raise ValueError(f"{path}: not a Lightning checkpoint (no 'state_dict')")
    have = {k: tuple(v.shape) for k, v in ckpt["state_dict"].items()}
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    mismatched = [f"{k}: checkpoint {have[k]} vs model {want[k]}" for k in want if k in have and have[k] != want[k]]
    missing = sorted(set(want) - set(have))
    unexpected = sorted(set(have) - set(want))
    if mismatched or missing or unexpected:
        parts = []
        if mismatched:
            parts.append(f"shape mismatch in {len(mismatched)} tensors, e.g. " + "; ".join(mismatched[:3]))
        if missing:
            parts.append(f"missing {len(missing)} tensors, e.g. {missing[:3]}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} tensors, e.g. {unexpected[:3]}")
        hp = ckpt.get("hyper_parameters", {})
        shown = {k: hp[k] for k in ("obs_spec", "action_dim", "chunk_size", "history", "backbone") if k in hp}
        raise ValueError(f"{path}: checkpoint was made for another model ({' | '.join(parts)}). Its model config: {shown}")
