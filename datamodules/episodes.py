"""ACT's episode files, the project's own layout too (so ACT datasets read unchanged): the format, its reader
``EpisodeDataset`` and ``EpisodeDataModule``. One HDF5 file per episode:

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
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from mtil.batch import ACTION, INDEX, OBS
from datamodules.base import TrajectoryDataModule, is_camera, resize_frames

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


def episode_info(path: str | Path) -> dict[str, Any]:
    """What ``write_episode`` recorded about how an episode was made (``mtil_info``); {} for ACT's own files."""
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs.get("mtil_info", "{}"))


def write_episode(
    path: str | Path,
    action: np.ndarray,
    lowdim: Mapping[str, np.ndarray],
    images: Mapping[str, np.ndarray] | None = None,
    info: Mapping[str, Any] | None = None,
    sim: bool = True,
    compression: str | None = None,
    extra: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write one episode atomically (temporary file + rename). ``extra``: per-step arrays stored at the top level
    beside ``action`` with their own dtype (e.g. the sequential task's ``stage``); readers ignore them."""
    path = Path(path)
    n = len(action)
    for key, arr in {**lowdim, **(images or {}), **(extra or {})}.items():
        if len(arr) != n:
            raise ValueError(f"write_episode {path}: observation {key!r} has {len(arr)} steps, action has {n}")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["sim"] = sim
            if info:
                f.attrs["mtil_info"] = json.dumps(dict(info))
            f.create_dataset("action", data=np.asarray(action, np.float32))
            for key, arr in (extra or {}).items():
                f.create_dataset(key, data=np.asarray(arr))
            obs = f.create_group("observations")
            for key, arr in lowdim.items():
                obs.create_dataset(key, data=np.asarray(arr, np.float32))
            if images:
                img = obs.create_group("images")
                for cam, arr in images.items():
                    # one chunk per frame, as ACT's record_sim_episodes.py writes them (a frame reads alone)
                    img.create_dataset(cam, data=np.asarray(arr, np.uint8), compression=compression,
                                       chunks=(1, *arr.shape[1:]) if len(arr) else None)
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


FRAME_BLOCK = 64  # frames read and mapped at a time by ``read_episode(frames_map=...)``


def read_episode(path: str | Path, lowdim_keys: Sequence[str], cameras: Sequence[str] = (), action_dim: int | None = None,
                 steps: np.ndarray | None = None, frames_map: Callable[[np.ndarray], torch.Tensor] | None = None) -> dict[str, Any]:
    """Read the chosen keys of one episode: {"action": (T, A), "lowdim": {key: (T, D)}, "images": {cam: (T, H, W, 3)}};
    with ``steps``, the frames of those steps only (n, H, W, 3), read alone (one HDF5 chunk per frame).
    ``frames_map`` (e.g. a resize): applied to blocks of ``FRAME_BLOCK`` frames as they are read, the results
    concatenated, so a camera's stored frames are never all in memory at once."""
    path = Path(path)
    if steps is not None:
        uniq, inverse = np.unique(steps, return_inverse=True)
    with _open(path) as f:
        try:
            action = np.asarray(_dataset(f, path, "action")[()], np.float32)
            lowdim = {k: np.asarray(_dataset(f, path, f"observations/{k}")[()], np.float32) for k in lowdim_keys}
            images = {}
            for c in cameras:
                frames = _dataset(f, path, f"observations/images/{c}")
                if frames_map is not None and steps is None:
                    blocks = [frames_map(np.asarray(frames[i : i + FRAME_BLOCK])) for i in range(0, len(frames), FRAME_BLOCK)]
                    images[c] = torch.cat(blocks) if blocks else frames_map(np.asarray(frames[:0]))
                elif frames_map is not None:
                    images[c] = frames_map(np.asarray(frames[uniq]))[torch.from_numpy(inverse)]
                else:
                    images[c] = np.asarray(frames[()]) if steps is None else np.asarray(frames[uniq])[inverse]
        except OSError as e:
            raise OSError(f"{path}: read failed ({e}); the file may be truncated or corrupt") from e
    if action.ndim != 2 or (action_dim is not None and action.shape[1] != action_dim):
        raise ValueError(f"{path}: 'action' has shape {action.shape}, expected (T, {action_dim if action_dim else 'A'})")
    for key, arr in {**lowdim, **({} if steps is not None else images)}.items():
        if len(arr) != len(action):
            raise ValueError(f"{path}: {key!r} has {len(arr)} steps but 'action' has {len(action)}")
    return {"action": action, "lowdim": lowdim, "images": images}


# ------------------------------------------------------------------------------------------------- the reader
class EpisodeDataset(Dataset):
    """Item i: {OBS: {key: (T, D) float32, camera: (T, 3, H, W) uint8}, ACTION: (T, A), INDEX: i}, one file per
    item, opened on demand (image datasets never have to fit in memory)."""

    def __init__(self, files: list[Path], lowdim_keys: list[str], cameras: list[str], action_dim: int,
                 image_size: tuple[int, int] | None = None) -> None:
        self.files, self.lowdim_keys, self.cameras = files, lowdim_keys, cameras
        self.action_dim, self.image_size = action_dim, image_size
        self.feature_dirs: dict[str, Path] = {}  # camera -> cached frozen-backbone features (episode_i.npy)
        self._lengths: list[int] | None = None  # read from the files on first use

    def __len__(self) -> int:
        return len(self.files)

    def lengths(self) -> list[int]:
        """Steps of every episode, from the file metadata only (no arrays read); read once, then remembered (the
        loader, the batch padding and the start-up notes all ask)."""
        if self._lengths is None:
            out = []
            for p in self.files:
                with _open(p) as f:
                    out.append(int(_dataset(f, p, "action").shape[0]))
            self._lengths = out
        return list(self._lengths)

    def lowdim_arrays(self, i: int) -> dict[str, np.ndarray]:
        ep = read_episode(self.files[i], self.lowdim_keys, (), self.action_dim)
        return {"action": ep["action"], **ep["lowdim"]}

    def frames(self, i: int, cam: str) -> torch.Tensor:
        """(T, 3, H, W) uint8 frames of one camera of episode i, resized as configured."""
        return self._read(i, [], [cam])["images"][cam]

    def _frames(self, frames: np.ndarray) -> torch.Tensor:
        return resize_frames(frames, self.image_size)

    def _read(self, i: int, lowdim_keys: list[str], cameras: list[str], steps: np.ndarray | None = None) -> dict[str, Any]:
        """``read_episode`` with the frames as (n, 3, H, W) uint8 tensors; resized frames are resized block by block
        as they are read (in float, a whole 480x640 episode would take 1.5 GB before it is resized)."""
        resize = self.image_size is not None
        ep = read_episode(self.files[i], lowdim_keys, cameras, self.action_dim, steps=steps,
                          frames_map=self._frames if resize else None)
        if not resize:
            ep["images"] = {c: self._frames(v) for c, v in ep["images"].items()}
        return ep

    def read_steps(self, i: int, steps: np.ndarray) -> dict[str, Any]:
        """Item i with its observations at ``steps`` only (a window): only those frames are read from the file."""
        live = [c for c in self.cameras if c not in self.feature_dirs]
        ep = self._read(i, self.lowdim_keys, live, steps=steps)
        obs: dict[str, torch.Tensor] = {k: torch.from_numpy(v[steps]) for k, v in ep["lowdim"].items()}
        for cam, d in self.feature_dirs.items():
            obs[cam] = torch.from_numpy(np.load(d / f"{self.files[i].stem}.npy", mmap_mode="r")[steps].astype(np.float32))
        obs.update(ep["images"])
        return {OBS: obs, ACTION: torch.from_numpy(ep["action"]), INDEX: i}

    def describe(self, i: int) -> str:
        """Where item i comes from (recorded with exported shards)."""
        return str(self.files[i])

    def __getitem__(self, i: int) -> dict[str, Any]:
        live = [c for c in self.cameras if c not in self.feature_dirs]
        ep = self._read(i, self.lowdim_keys, live)
        obs: dict[str, torch.Tensor] = {k: torch.from_numpy(v) for k, v in ep["lowdim"].items()}
        for cam, d in self.feature_dirs.items():
            obs[cam] = torch.from_numpy(np.load(d / f"{self.files[i].stem}.npy").astype(np.float32))  # (T, F)
        obs.update(ep["images"])
        return {OBS: obs, ACTION: torch.from_numpy(ep["action"]), INDEX: i}


class EpisodeDataModule(TrajectoryDataModule):
    """Episodes in the project's (= ACT's) layout from ``data_dir``.

    Args:
        data_dir: directory of ``episode_{i}.hdf5`` files.
        lowdim_keys: vectors under /observations to use (None: all of them).
        cameras: cameras under /observations/images to use.
        Other arguments: see ``TrajectoryDataModule`` (the split is by episode file).
    """

    def __init__(self, data_dir: str = "data/episodes", lowdim_keys: list[str] | None = None, cameras: list[str] | None = None,
                 image_size: tuple[int, int] | None = None, batch_size: int = 8, val_fraction: float = 0.1,
                 split_seed: int = 0, num_workers: int = 0, bucket: bool = True, augment_noise: float = 0.0) -> None:
        super().__init__(lowdim_keys, image_size, batch_size, val_fraction, split_seed, num_workers, bucket, augment_noise)
        self.data_dir = Path(data_dir)
        self.camera_args = list(cameras or [])
        self._file_spec: tuple[dict[str, tuple[int, ...]], int] | None = None

    def files(self) -> list[Path]:
        files = list_episodes(self.data_dir)
        if not files:
            raise FileNotFoundError(f"no episode_*.hdf5 files in {str(self.data_dir)!r}")
        return files

    def file_spec(self) -> tuple[dict[str, tuple[int, ...]], int]:
        """(per-step shapes: low-dim (D,), cameras (H, W, 3); action dim) as the first file says, read once."""
        if self._file_spec is None:
            lowdim, images, action_dim = episode_keys(self.files()[0])
            self._file_spec = {**lowdim, **images}, action_dim
        return self._file_spec

    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        return self.file_spec()

    def describe_source(self) -> str:
        return str(self.data_dir)

    @property
    def lowdim_keys(self) -> list[str]:
        return super().obs_keys  # the configured ones, else every stored vector

    @property
    def obs_keys(self) -> list[str]:
        return self.lowdim_keys + self.camera_args

    @property
    def obs_spec(self) -> dict[str, list[int]]:
        shapes, _ = self.stored_shapes()
        for k in self.obs_keys:
            kind = "camera" if k in self.camera_args else "low-dim key"
            found = sorted(n for n, s in shapes.items() if is_camera(s) == (kind == "camera"))
            if k not in found:
                raise KeyError(f"{self.data_dir}: {kind} {k!r} not in the episodes (has: {found})")
        return super().obs_spec

    def trajectory_ids(self) -> list[Path]:
        return self.files()

    def make_dataset(self, ids: list[Path], train: bool) -> EpisodeDataset:
        return EpisodeDataset(ids, self.lowdim_keys, self.camera_args, self.action_dim, self.image_size)

    def data_ready(self) -> bool:
        list_episodes(self.data_dir)  # fails early (in prepare_data) with the path when it is missing
        return True
