"""The project's trajectory files: one HDF5 file per episode, in ACT's layout (so ACT datasets read unchanged).

    episode_{i}.hdf5
      attrs: sim (bool), and optionally mtil_info (JSON)
      /action                         (T, A) float
      /observations/<key>             (T, D) float      low-dimensional (ACT: qpos, qvel; ours: state, env_state)
      /observations/images/<camera>   (T, H, W, 3) uint8

Files are written to a temporary name and renamed, so an interrupted writer never leaves a half file behind.
Every read error names the file and the key.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

EPISODE_RE = re.compile(r"^episode_(\d+)\.hdf5$")


def episode_path(directory: str | Path, index: int) -> Path:
    return Path(directory) / f"episode_{index}.hdf5"


def list_episodes(directory: str | Path) -> list[Path]:
    """Episode files in ``directory`` sorted by index; raises if the directory does not exist."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"episode directory {str(d)!r} does not exist")
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := EPISODE_RE.match(p.name))]
    return [p for _, p in sorted(found)]


def write_episode(
    path: str | Path,
    action: np.ndarray,
    lowdim: Mapping[str, np.ndarray],
    images: Mapping[str, np.ndarray] | None = None,
    info: Mapping[str, Any] | None = None,
    sim: bool = True,
    compression: str | None = None,
) -> Path:
    """Write one episode atomically (temporary file + rename)."""
    path = Path(path)
    n = len(action)
    for key, arr in {**lowdim, **(images or {})}.items():
        if len(arr) != n:
            raise ValueError(f"write_episode {path}: observation {key!r} has {len(arr)} steps, action has {n}")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["sim"] = sim
            if info:
                f.attrs["mtil_info"] = json.dumps(dict(info))
            f.create_dataset("action", data=np.asarray(action, np.float32))
            obs = f.create_group("observations")
            for key, arr in lowdim.items():
                obs.create_dataset(key, data=np.asarray(arr, np.float32))
            if images:
                img = obs.create_group("images")
                for cam, arr in images.items():
                    img.create_dataset(cam, data=np.asarray(arr, np.uint8), compression=compression,
                                       chunks=(1, *arr.shape[1:]) if compression else None)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _dataset(f: h5py.File, path: Path, key: str) -> h5py.Dataset:
    if key not in f:
        raise KeyError(f"{path}: no dataset {key!r} (has: {sorted(_all_datasets(f))})")
    return f[key]


def _all_datasets(f: h5py.File) -> list[str]:
    names: list[str] = []
    f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return names


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as e:  # truncated or not HDF5 at all
        raise OSError(f"{path}: cannot be read as HDF5 ({e}); the file may be truncated or corrupt") from e


def episode_keys(path: str | Path) -> tuple[dict[str, tuple[int, ...]], dict[str, tuple[int, ...]], int]:
    """(low-dim key -> (D,), camera -> (H, W, 3), action dim) of one episode file."""
    path = Path(path)
    with _open(path) as f:
        action = _dataset(f, path, "action")
        obs = f.get("observations")
        if obs is None:
            raise KeyError(f"{path}: no group 'observations'")
        lowdim = {k: tuple(v.shape[1:]) for k, v in obs.items() if isinstance(v, h5py.Dataset)}
        images = {k: tuple(v.shape[1:]) for k, v in obs["images"].items()} if "images" in obs else {}
        return lowdim, images, int(action.shape[-1])


def read_episode(path: str | Path, lowdim_keys: Sequence[str], cameras: Sequence[str] = (), action_dim: int | None = None) -> dict[str, Any]:
    """Read the chosen keys of one episode: {"action": (T, A), "lowdim": {key: (T, D)}, "images": {cam: (T, H, W, 3)}}."""
    path = Path(path)
    with _open(path) as f:
        try:
            action = np.asarray(_dataset(f, path, "action")[()], np.float32)
            lowdim = {k: np.asarray(_dataset(f, path, f"observations/{k}")[()], np.float32) for k in lowdim_keys}
            images = {c: np.asarray(_dataset(f, path, f"observations/images/{c}")[()]) for c in cameras}
        except OSError as e:
            raise OSError(f"{path}: read failed ({e}); the file may be truncated or corrupt") from e
    if action.ndim != 2 or (action_dim is not None and action.shape[1] != action_dim):
        raise ValueError(f"{path}: 'action' has shape {action.shape}, expected (T, {action_dim if action_dim else 'A'})")
    for key, arr in {**lowdim, **images}.items():
        if len(arr) != len(action):
            raise ValueError(f"{path}: {key!r} has {len(arr)} steps but 'action' has {len(action)}")
    return {"action": action, "lowdim": lowdim, "images": images}
