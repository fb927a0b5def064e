"""Finding and checking checkpoints for ``--ckpt_path``: a file, ``last``, or an MLflow run id."""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mtil.tracking import CKPT_RUN_KEY
from mtil.tracking import resolve_tracking_uri

RUN_ID_RE = re.compile(r"^[0-9a-f]{32}$")


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint on the CPU, memory-mapped; errors name the file."""
    path = Path(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e


def resolve_ckpt_path(value: str, root_dir: str | Path) -> Path:
    """``value`` as a file; ``last`` = the newest ``<root_dir>/<run>/last.ckpt``; a run id = that run's last.ckpt,
    downloaded from MLflow when it is not on this disk."""
    root = Path(root_dir)
    path = Path(value)
    if path.is_file():
        return path
    if value == "last":
        found = sorted(root.glob("*/last.ckpt"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise FileNotFoundError(
                f"--ckpt_path last: no {root}/<run>/last.ckpt (checkpoint.root_dir={str(root)!r}); train first or give a file"
            )
        return found[-1]
    if RUN_ID_RE.match(value):
        local = root / value / "last.ckpt"
        if local.is_file():
            return local
        import mlflow

        try:
            got = Path(mlflow.artifacts.download_artifacts(
                run_id=value, artifact_path="last/last.ckpt", dst_path=str(root / value / "_download"),
                tracking_uri=resolve_tracking_uri(),
            ))
        except Exception as e:  # noqa: BLE001
            raise FileNotFoundError(f"--ckpt_path {value}: MLflow run has no artifact last/last.ckpt at {resolve_tracking_uri()} ({e})") from e
        shutil.move(str(got), local)
        return local
    raise FileNotFoundError(f"--ckpt_path {value!r}: no such file, and not 'last' or an MLflow run id")


def run_id_of(path: str | Path) -> str | None:
    """The MLflow run a checkpoint was written by, if any."""
    info = load_checkpoint(path).get(CKPT_RUN_KEY) or {}
    return info.get("run_id")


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
