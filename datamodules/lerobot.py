"""LeRobot datasets (v3.0 and v2.x, parquet + video) from a local folder, and the project's data written as one.

The layout, as LeRobot documents it (read here with pyarrow and PyAV, not with the ``lerobot`` package, which
pins an older torch):

    meta/info.json        codebase_version, fps, features {key: {dtype, shape, names}}, data_path / video_path
                          templates, totals, splits {"train": "0:45", ...}
    v3.0  meta/stats.json, meta/tasks.parquet (task -> task_index),
          meta/episodes/chunk-XXX/file-XXX.parquet   one row per episode: episode_index, tasks, length,
                          data/chunk_index, data/file_index, dataset_from_index, dataset_to_index and, per video
                          key, videos/<key>/chunk_index, file_index, from_timestamp, to_timestamp
          data/chunk-XXX/file-XXX.parquet            many episodes per file, one row per frame
          videos/<key>/chunk-XXX/file-XXX.mp4        many episodes per file, one after the other
    v2.x  meta/episodes.jsonl, meta/tasks.jsonl, meta/episodes_stats.jsonl (v2.1) or meta/stats.json (v2.0),
          data/chunk-XXX/episode_XXXXXX.parquet, videos/chunk-XXX/<key>/episode_XXXXXX.mp4

Frame rows hold ``action``, ``observation.state``, optional ``observation.environment_state``, ``timestamp``,
``frame_index``, ``episode_index``, ``index``, ``task_index``; camera frames live in the videos (dtype ``video``)
or in the rows as encoded images (dtype ``image``).

Whole-trajectory training reads an episode's rows at once and decodes each of its videos in one sequential pass
from the episode's first frame (the cheap access pattern for a video codec); decoded frames can be cached.

A dataset written by ``export_lerobot`` also holds ``meta/mtil.json``: the data module it came from (so that
rollouts rebuild its environment, as the shard index does) and how its observations map onto LeRobot's keys (so
that reading it back gives the original observation names and shapes).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from datamodules.base import TrajectoryDataModule, instantiate, is_camera, resize_frames, stats_from_arrays
from datamodules.multitask import TASK_KEY, WithTaskCode
from mtil.batch import ACTION, INDEX, OBS

SUPPORTED = ("v2.0", "v2.1", "v3.0")
MTIL_META = "meta/mtil.json"
MTIL_FORMAT = "mtil-lerobot/1"
STATE, ENV_STATE, IMAGES = "observation.state", "observation.environment_state", "observation.images."
ENV_STATE_NAMES = ("env_state", "environment_state", "object")  # observations that describe the scene, not the robot
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CODECS = {"av1": "libsvtav1", "h264": "libx264"}


# --------------------------------------------------------------------------------------------- small readers
def _json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n}: not valid JSON ({e})") from e
    return rows


def read_parquet(path: Path, columns: Sequence[str] | None = None, what: str = "") -> Any:
    """A pyarrow table of ``path``; an unreadable (truncated, not parquet) or missing file is refused naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist{f' ({what})' if what else ''}")
    try:
        return pq.read_table(path, columns=list(columns) if columns is not None else None)
    except (pa.ArrowException, OSError) as e:
        raise OSError(f"{path}: cannot be read as parquet{f' ({what})' if what else ''}: {e}; the file may be "
                      "truncated or corrupt (download it again)") from e


def column_array(table: Any, name: str, path: Path) -> np.ndarray:
    """(rows, D) (or (rows,) for a scalar column) numpy array of a fixed- or variable-size list column."""
    import pyarrow as pa

    if name not in table.column_names:
        raise KeyError(f"{path}: no column {name!r} (has: {sorted(table.column_names)})")
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        flat = np.asarray(col.flatten())
        rows = len(col)
        if rows and flat.size % rows:
            raise ValueError(f"{path}: column {name!r} holds lists of different lengths")
        return flat.reshape(rows, -1 if rows else 0)
    return np.asarray(col)


def policy_name(key: str) -> str:
    """The observation name the policy gets for a LeRobot key: ``observation.state`` -> ``state``,
    ``observation.images.top`` -> ``top``, ``observation.image`` -> ``image`` (dots cannot name modules)."""
    name = key.removeprefix("observation.").removeprefix("images.")
    return name.replace(".", "_")


class LeRobotFolder:
    """The metadata of a local LeRobot dataset: features, episodes (rows and video ranges), tasks, statistics."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"LeRobot dataset folder {str(self.root)!r} does not exist (download one with "
                                    "`hf download --repo-type dataset <repo_id> --local-dir DIR`)")
        self.info_path = self.root / "meta" / "info.json"
        self.info = _json(self.info_path)
        self.version = str(self.info.get("codebase_version", "?"))
        if self.version not in SUPPORTED:
            raise ValueError(f"{self.info_path}: codebase_version {self.version!r} is not supported (supported: "
                             f"{', '.join(SUPPORTED)}); convert older datasets with LeRobot's own conversion scripts")
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise KeyError(f"{self.info_path}: no {key!r}")
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        mtil = self.root / MTIL_META
        self.mtil: dict[str, Any] = _json(mtil) if mtil.is_file() else {}
        self.episodes = self._episodes_v3() if self.version == "v3.0" else self._episodes_v2()
        if not self.episodes:
            raise ValueError(f"{self.root}: the dataset has no episodes")

    # -------------------------------------------------------------------------------------------- features
    def dtype(self, key: str) -> str:
        return str(self.features[key]["dtype"])

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]

    @property
    def vector_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if k.startswith("observation.") and k not in self.camera_keys]

    def camera_shape(self, key: str) -> tuple[int, int, int]:
        """(H, W, 3) of a camera, whatever order its ``names`` give (LeRobot writes (H, W, C) or (C, H, W))."""
        ft = self.features[key]
        shape, names = list(ft["shape"]), [str(n).lower() for n in (ft.get("names") or [])]
        if len(shape) != 3:
            raise ValueError(f"{self.info_path}: camera {key!r} has shape {shape}, expected 3 dimensions")
        if names[:1] in (["channels"], ["channel"]) or shape[0] == 3 and shape[-1] != 3:
            shape = shape[1:] + shape[:1]
        return int(shape[0]), int(shape[1]), 3

    def check_key(self, key: str) -> None:
        if key not in self.features:
            found = sorted(k for k in self.features if k not in FRAME_COLUMNS)
            raise KeyError(f"{self.info_path}: no feature {key!r} (has: {found})")

    # -------------------------------------------------------------------------------------------- episodes
    def _episodes_v3(self) -> list[dict[str, Any]]:
        folder = self.root / "meta" / "episodes"
        files = sorted(folder.glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"{folder}: no chunk-*/file-*.parquet episode metadata")
        video_keys = [k for k in self.camera_keys if self.dtype(k) == "video"]
        need = ["episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"]
        need += [f"videos/{k}/{c}" for k in video_keys for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        out = []
        for path in files:
            table = read_parquet(path, None, "episode metadata")
            missing = [c for c in need if c not in table.column_names]
            if missing:
                raise KeyError(f"{path}: episode metadata lacks {missing}")
            cols = {c: table.column(c).to_pylist() for c in need}
            tasks = table.column("tasks").to_pylist() if "tasks" in table.column_names else [[]] * table.num_rows
            for r in range(table.num_rows):
                videos = {k: (self.info["video_path"].format(video_key=k, chunk_index=cols[f"videos/{k}/chunk_index"][r],
                                                             file_index=cols[f"videos/{k}/file_index"][r]),
                              float(cols[f"videos/{k}/from_timestamp"][r]), float(cols[f"videos/{k}/to_timestamp"][r]))
                          for k in video_keys}
                out.append({"index": int(cols["episode_index"][r]), "length": int(cols["length"][r]),
                            "tasks": list(tasks[r] or []),
                            "data": self.info["data_path"].format(chunk_index=cols["data/chunk_index"][r],
                                                                  file_index=cols["data/file_index"][r]),
                            "rows": (int(cols["dataset_from_index"][r]), int(cols["dataset_to_index"][r])),
                            "videos": videos})
        return sorted(out, key=lambda e: e["index"])

    def _episodes_v2(self) -> list[dict[str, Any]]:
        rows = _jsonl(self.root / "meta" / "episodes.jsonl")
        chunk = int(self.info.get("chunks_size", 1000))
        video_keys = [k for k in self.camera_keys if self.dtype(k) == "video"]
        out = []
        for r in rows:
            ep, length = int(r["episode_index"]), int(r["length"])
            fmt = {"episode_chunk": ep // chunk, "episode_index": ep}
            out.append({"index": ep, "length": length, "tasks": list(r.get("tasks") or []),
                        "data": self.info["data_path"].format(**fmt), "rows": None,
                        "videos": {k: (self.info["video_path"].format(video_key=k, **fmt), 0.0, length / self.fps)
                                   for k in video_keys}})
        return sorted(out, key=lambda e: e["index"])

    def tasks(self) -> list[str]:
        """Task strings in ``task_index`` order (empty when the dataset has no task table)."""
        if self.version == "v3.0":
            path = self.root / "meta" / "tasks.parquet"
            if not path.is_file():
                return []
            table = read_parquet(path, None, "task table")
            names = [c for c in table.column_names if c != "task_index"]
            if "task_index" not in table.column_names or not names:
                raise KeyError(f"{path}: expected columns 'task' and 'task_index' (has: {table.column_names})")
            pairs = sorted(zip(table.column("task_index").to_pylist(), table.column(names[0]).to_pylist()))
            return [t for _, t in pairs]
        path = self.root / "meta" / "tasks.jsonl"
        return [r["task"] for r in sorted(_jsonl(path), key=lambda r: r["task_index"])] if path.is_file() else []

    def splits(self) -> dict[str, list[int]]:
        """info.json's splits ("a:b" episode ranges) as episode index lists."""
        out = {}
        for name, spec in (self.info.get("splits") or {}).items():
            try:
                a, b = (int(x) for x in str(spec).split(":"))
            except ValueError as e:
                raise ValueError(f"{self.info_path}: split {name!r} is {spec!r}, expected 'start:end'") from e
            out[name] = list(range(a, b))
        return out

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """The dataset's own statistics {feature: {mean, std, min, max}} (v3.0/v2.0 stats.json; v2.1 aggregated
        from the per-episode ones, weighted by their counts)."""
        path = self.root / "meta" / "stats.json"
        if path.is_file():
            return {k: {s: np.asarray(v[s], np.float64) for s in ("mean", "std", "min", "max") if s in v}
                    for k, v in _json(path).items()}
        per_episode = self.root / "meta" / "episodes_stats.jsonl"
        if not per_episode.is_file():
            raise FileNotFoundError(f"{self.root}: no meta/stats.json or meta/episodes_stats.jsonl; use stats: recompute")
        acc: dict[str, list[dict[str, np.ndarray]]] = {}
        for row in _jsonl(per_episode):
            for k, v in row["stats"].items():
                acc.setdefault(k, []).append({s: np.asarray(x, np.float64) for s, x in v.items()})
        out = {}
        for k, parts in acc.items():
            n = np.array([float(np.asarray(p["count"]).reshape(-1)[0]) for p in parts])
            mean = sum(w * p["mean"] for w, p in zip(n, parts)) / n.sum()
            var = sum(w * (p["std"] ** 2 + (p["mean"] - mean) ** 2) for w, p in zip(n, parts)) / n.sum()
            out[k] = {"mean": mean, "std": np.sqrt(var), "min": np.min([p["min"] for p in parts], 0),
                      "max": np.max([p["max"] for p in parts], 0)}
        return out


# -------------------------------------------------------------------------------------------------- videos
def decode_episode(path: Path, start: float, times: np.ndarray, fps: float, where: str) -> np.ndarray:
    """(T, H, W, 3) uint8 frames of one episode: the frames shown at ``start + times`` (seconds), decoded in one
    pass from the key frame before the first of them (a window's frames need only their own stretch). A file that cannot be decoded, or a frame that is not there within
    half a frame period, is refused naming the file and the episode."""
    import av

    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist ({where})")
    tol = 0.5 / fps
    want = start + np.asarray(times, np.float64)
    first = float(want.min()) if len(want) else start
    end = float(want.max()) + tol if len(want) else start
    got_t: list[float] = []
    got: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if first > tol:
                container.seek(int((first - tol) / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = float(frame.time) if frame.time is not None else float(frame.pts * stream.time_base)
                if t < first - tol:
                    continue
                if t > end:
                    break
                got_t.append(t)
                got.append(frame.to_ndarray(format="rgb24"))
    except (av.error.FFmpegError, IndexError, ValueError) as e:
        raise OSError(f"{path}: cannot decode the video ({where}): {e}") from e
    if not got:
        raise ValueError(f"{path}: no frames between {first:.3f} s and {end:.3f} s ({where}); the video is shorter "
                         "than its episode metadata says")
    have = np.asarray(got_t)
    pick = np.clip(np.searchsorted(have, want), 1, len(have) - 1) if len(have) > 1 else np.zeros(len(want), int)
    if len(have) > 1:
        pick = np.where(np.abs(have[pick - 1] - want) <= np.abs(have[pick] - want), pick - 1, pick)
    off = np.abs(have[pick] - want)
    if (off > tol).any():
        step = int(np.argmax(off > tol))
        raise ValueError(f"{path}: no frame at {want[step]:.3f} s (step {step}, {where}); the nearest is "
                         f"{off[step] * 1000:.1f} ms away")
    return np.stack([got[i] for i in pick])


# -------------------------------------------------------------------------------------------------- dataset
class LeRobotEpisodes(Dataset):
    """Item i: {OBS: {name: (T, D) float32, camera: (T, 3, H, W) uint8[, task: (T, K)]}, ACTION: (T, A), INDEX: i}
    for the i-th of ``episodes`` (records of ``LeRobotFolder``). ``vectors``: policy name -> (LeRobot key, first
    dim, last dim); ``cameras``: policy name -> LeRobot key."""

    def __init__(self, folder: LeRobotFolder, episodes: list[dict[str, Any]], vectors: dict[str, tuple[str, int, int]],
                 cameras: dict[str, str], action_key: str, image_size: tuple[int, int] | None = None,
                 codes: dict[int, np.ndarray] | None = None, frame_cache: Path | None = None) -> None:
        self.folder, self.episodes, self.vectors, self.cameras = folder, episodes, vectors, cameras
        self.action_key, self.image_size, self.codes, self.frame_cache = action_key, image_size, codes, frame_cache
        self._rows: dict[str, Any] = {}  # data file -> its needed columns as arrays (the last few files read)

    def __len__(self) -> int:
        return len(self.episodes)

    def lengths(self) -> list[int]:
        return [int(e["length"]) for e in self.episodes]

    def describe(self, i: int) -> str:
        e = self.episodes[i]
        return f"{self.folder.root / e['data']}: episode {e['index']}"

    def _file_arrays(self, rel: str, ep: int) -> dict[str, np.ndarray]:
        if rel not in self._rows:
            path = self.folder.root / rel
            keys = {self.action_key, "episode_index", *(k for k, _, _ in self.vectors.values())}
            keys |= {"timestamp"} if "timestamp" in self.folder.features else set()
            images = [k for k in self.cameras.values() if self.folder.dtype(k) == "image"]
            table = read_parquet(path, None, f"episode {ep}")
            cols: dict[str, Any] = {k: column_array(table, k, path) for k in keys}
            for k in images:
                cols[k] = table.column(k).to_pylist()
            if len(self._rows) >= 4:  # a few files held (v3.0 files hold many episodes each)
                self._rows.pop(next(iter(self._rows)))
            self._rows[rel] = cols
        return self._rows[rel]

    def _rows_of(self, i: int) -> tuple[dict[str, Any], slice]:
        e = self.episodes[i]
        cols = self._file_arrays(e["data"], e["index"])
        hit = np.flatnonzero(cols["episode_index"].reshape(-1) == e["index"])
        if len(hit) != e["length"] or (len(hit) and hit[-1] - hit[0] + 1 != len(hit)):
            raise ValueError(f"{self.describe(i)}: {len(hit)} contiguous rows in the data file, the episode metadata "
                             f"says {e['length']}; the data file may be truncated or from another version")
        return cols, slice(int(hit[0]), int(hit[-1]) + 1) if len(hit) else slice(0, 0)

    def lowdim_arrays(self, i: int) -> dict[str, np.ndarray]:
        cols, rows = self._rows_of(i)
        out = {"action": np.array(cols[self.action_key][rows], np.float32).reshape(rows.stop - rows.start, -1)}
        for name, (key, a, b) in self.vectors.items():
            v = np.array(cols[key][rows], np.float32).reshape(rows.stop - rows.start, -1)
            out[name] = v[:, a:b]
        if self.codes is not None:
            out[TASK_KEY] = np.tile(self.codes[i], (len(out["action"]), 1))
        return out

    def _cache_file(self, i: int, name: str) -> Path | None:
        """Where the decoded frames of item i's camera ``name`` are cached: named by the episode, the size and a
        digest of the dataset folder and video range, so that one cache folder can serve several datasets."""
        if self.frame_cache is None:
            return None
        e, key = self.episodes[i], self.cameras[name]
        h, w = self.image_size or self.folder.camera_shape(key)[:2]
        where = json.dumps([str(self.folder.root.resolve()), key, e["videos"].get(key), e["data"], e["length"]])
        digest = hashlib.sha1(where.encode()).hexdigest()[:10]
        return self.frame_cache / name / f"episode_{e['index']:06d}_{h}x{w}_{digest}.npy"

    def frames(self, i: int, name: str, steps: np.ndarray | None = None) -> torch.Tensor:
        """(T, 3, H, W) uint8 frames of camera ``name`` of item i (decoded, or from the frame cache); with
        ``steps``, those steps' frames only (decoded from the key frame before the first of them)."""
        e, key = self.episodes[i], self.cameras[name]
        cached = self._cache_file(i, name)
        if cached is not None and cached.is_file():
            frames = np.load(cached, mmap_mode="r")
            return torch.from_numpy(np.ascontiguousarray(frames if steps is None else frames[steps]))
        cols, rows = self._rows_of(i)
        pick = slice(None) if steps is None or cached is not None else np.asarray(steps)
        if self.folder.dtype(key) == "image":
            from PIL import Image

            encoded = np.asarray(cols[key][rows], dtype=object)[pick]
            raw = np.stack([np.asarray(Image.open(io.BytesIO(v["bytes"])).convert("RGB")) for v in encoded])
        else:
            times = np.asarray(cols["timestamp"][rows], np.float64).reshape(-1) if "timestamp" in cols else \
                np.arange(e["length"]) / self.folder.fps
            rel, start, _ = e["videos"][key]
            raw = decode_episode(self.folder.root / rel, start, times[pick], self.folder.fps, f"episode {e['index']}, {key}")
        img = resize_frames(raw, self.image_size).contiguous()
        if cached is not None:  # the whole episode was decoded: keep it, then serve the steps asked for
            cached.parent.mkdir(parents=True, exist_ok=True)
            tmp = cached.with_name(f".{cached.stem}.tmp{os.getpid()}.npy")
            np.save(tmp, img.numpy())
            os.replace(tmp, cached)
            if steps is not None:
                img = img[torch.from_numpy(np.asarray(steps))]
        return img

    def __getitem__(self, i: int) -> dict[str, Any]:
        arrays = self.lowdim_arrays(i)
        obs: dict[str, torch.Tensor] = {k: torch.from_numpy(v) for k, v in arrays.items() if k != "action"}
        for name in self.cameras:
            obs[name] = self.frames(i, name)
        return {OBS: obs, ACTION: torch.from_numpy(arrays["action"]), INDEX: i}

    def read_steps(self, i: int, steps: np.ndarray) -> dict[str, Any]:
        """Item i with its observations at ``steps`` only (a window of a window-trained policy): only the stretch
        of video those frames sit in is decoded."""
        arrays = self.lowdim_arrays(i)
        idx = np.asarray(steps)
        obs: dict[str, torch.Tensor] = {k: torch.from_numpy(v[idx]) for k, v in arrays.items() if k != "action"}
        for name in self.cameras:
            obs[name] = self.frames(i, name, idx)
        return {OBS: obs, ACTION: torch.from_numpy(arrays["action"]), INDEX: i}


# ---------------------------------------------------------------------------------------------- data module
class LeRobotDataModule(TrajectoryDataModule):
    """A local LeRobot dataset (v3.0 or v2.x) as whole trajectories.

    Args:
        root: the dataset folder (holds ``meta/info.json``); e.g. ``hf download --repo-type dataset
            lerobot/aloha_sim_insertion_human --local-dir data/lerobot/aloha_sim_insertion_human``.
        obs_keys: LeRobot features the policy receives (``observation.state``, ``observation.environment_state``,
            ``observation.images.<camera>``, ...); default: every ``observation.*`` feature. The policy sees
            them as ``state``, ``environment_state``, ``<camera>`` (or, for a dataset this project exported, under
            the names of the data it came from).
        action_key: the action feature.
        image_size: (H, W) to resize camera frames to; None keeps the stored size.
        stats: ``recompute`` (the training split's, as every data module of the project) or ``dataset`` (the
            dataset's own ``meta/stats.json``, over all its episodes, as LeRobot uses them).
        task_embedding: ``auto`` (a learned embedding when the dataset has several tasks, else none),
            ``learned``, ``text`` (the task strings embedded by ``text_encoder``, a local model folder) or ``none``.
        episodes: use only these episode indices (default: all).
        frame_cache: folder for decoded (and resized) frames, one ``.npy`` per episode and camera, so that each
            video is decoded once; None decodes every epoch.
        rename: policy names for LeRobot features, e.g. ``{observation.state: qpos}``, so that the policy's
            observations match an environment's (below).
        env: a data module (``{class_path, init_args}``) whose environment runs the rollouts of this data, for a
            dataset recorded in a simulator this project has, e.g. LeRobot's ``aloha_sim_insertion_human`` and
            ``datamodules.act.ACTDataModule`` with ``task: sim_insertion`` (see ``conf/lerobot.yaml``); default:
            the one recorded by ``export-lerobot`` in ``meta/mtil.json``, else none.
        val_fraction, split_seed: a seeded split by episode, used when info.json's ``splits`` has no
            validation split (``val``, ``validation`` or ``test``).
        batch_size, num_workers, bucket, augment_noise: as in the other data modules.
    """

    def __init__(self, root: str = "data/lerobot/dataset", obs_keys: list[str] | None = None, action_key: str = "action",
                 image_size: tuple[int, int] | None = None, stats: Literal["recompute", "dataset"] = "recompute",
                 task_embedding: Literal["auto", "learned", "text", "none"] = "auto", text_encoder: str | None = None,
                 episodes: list[int] | None = None, frame_cache: str | None = None,
                 rename: dict[str, str] | None = None, env: dict[str, Any] | None = None, val_fraction: float = 0.1,
                 split_seed: int = 0, batch_size: int = 8, num_workers: int = 0, bucket: bool = True,
                 augment_noise: float = 0.0) -> None:
        super().__init__(None, image_size, batch_size, val_fraction, split_seed, num_workers, bucket, augment_noise)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        if stats not in ("recompute", "dataset"):
            raise ValueError(f"stats must be 'recompute' or 'dataset', got {stats!r}")
        if task_embedding not in ("auto", "learned", "text", "none"):
            raise ValueError(f"task_embedding must be 'auto', 'learned', 'text' or 'none', got {task_embedding!r}")
        self.folder = LeRobotFolder(root)
        self.root, self.action_key, self.stats_mode = Path(root), action_key, stats
        self.task_embedding, self.text_encoder = task_embedding, text_encoder
        self.frame_cache = Path(frame_cache) if frame_cache else None
        self.folder.check_key(action_key)
        chosen = list(obs_keys) if obs_keys is not None else self.folder.vector_keys + self.folder.camera_keys
        for k in [*chosen, *(rename or {})]:
            self.folder.check_key(k)
        self.rename, self.env_spec = dict(rename or {}), env
        self.vectors, self.camera_map = self._names(chosen)
        if episodes is not None:
            have = {e["index"] for e in self.folder.episodes}
            missing = sorted(set(episodes) - have)
            if missing:
                raise KeyError(f"{self.folder.root}: no episode(s) {missing[:10]} (has {len(have)} episodes)")
            keep = set(episodes)
            self.folder.episodes = [e for e in self.folder.episodes if e["index"] in keep]
        self._codes: np.ndarray | None = None

    def _names(self, chosen: list[str]) -> tuple[dict[str, tuple[str, int, int]], dict[str, str]]:
        """Policy names of the chosen features: ``rename``'s, else the exporter's original names
        (``meta/mtil.json``) where it recorded them, else ``policy_name``."""
        parts = dict(self.folder.mtil.get("parts") or {})
        for key, name in self.rename.items():
            dim = 3 if key in self.folder.camera_keys else int(np.prod(self.folder.features[key]["shape"]))
            parts[key] = [[name, dim]]
        vectors: dict[str, tuple[str, int, int]] = {}
        cameras: dict[str, str] = {}
        for key in chosen:
            if key in self.folder.camera_keys:
                names = [n for n, _ in parts.get(key, [])] or [policy_name(key)]
                cameras[names[0]] = key
                continue
            dim = int(np.prod(self.folder.features[key]["shape"]))
            split = parts.get(key) or [[policy_name(key), dim]]
            start = 0
            for name, d in split:
                vectors[name] = (key, start, start + int(d))
                start += int(d)
            if start != dim:
                raise ValueError(f"{self.folder.root / MTIL_META}: parts of {key!r} add up to {start}, the feature has {dim}")
        clash = set(vectors) & set(cameras) | ({TASK_KEY} & (set(vectors) | set(cameras)))
        if clash:
            raise ValueError(f"{self.folder.info_path}: observation names {sorted(clash)} are taken twice; choose obs_keys")
        return vectors, cameras

    # ------------------------------------------------------------------------------------------ what it holds
    def describe_source(self) -> str:
        return str(self.folder.root)

    @property
    def obs_keys(self) -> list[str]:
        return list(self.vectors) + list(self.camera_map)

    @property
    def cameras(self) -> list[str]:
        return list(self.camera_map)

    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        shapes: dict[str, tuple[int, ...]] = {n: (b - a,) for n, (_, a, b) in self.vectors.items()}
        shapes.update({n: self.folder.camera_shape(k) for n, k in self.camera_map.items()})
        return shapes, int(np.prod(self.folder.features[self.action_key]["shape"]))

    def task_strings(self) -> list[str]:
        """Each episode's task (its first), in episode order."""
        table = self.folder.tasks()
        out = []
        for e in self.folder.episodes:
            t = e["tasks"][0] if e["tasks"] else (table[0] if len(table) == 1 else "")
            out.append(t)
        return out

    @property
    def distinct_tasks(self) -> list[str]:
        return sorted(set(self.task_strings()))

    @property
    def codes(self) -> np.ndarray | None:
        """(K, D) per-task vectors over ``distinct_tasks`` (None: no task observation)."""
        mode = self.task_embedding
        if mode == "auto":
            mode = "learned" if len(self.distinct_tasks) > 1 else "none"
        if mode == "none":
            return None
        if self._codes is None:
            if mode == "learned":
                self._codes = np.eye(len(self.distinct_tasks), dtype=np.float32)
            else:
                from datamodules.libero import embed_instructions

                self._codes = embed_instructions(self.distinct_tasks, self.text_encoder)
        return self._codes

    @property
    def num_tasks(self) -> int:
        return max(len(self.distinct_tasks), 1)

    @property
    def task_names(self) -> list[str]:
        return self.distinct_tasks or [self.describe_source()]

    def extra_spec(self) -> dict[str, list[int]]:
        return {TASK_KEY: [int(self.codes.shape[1])]} if self.codes is not None else {}

    # ---------------------------------------------------------------------------------------------- the split
    def trajectory_ids(self) -> list[int]:
        return list(range(len(self.folder.episodes)))

    def filter_split(self) -> tuple[list[int], list[int]] | None:
        splits = self.folder.splits()
        val_name = next((n for n in ("val", "validation", "test") if n in splits), None)
        if val_name is None:
            return None
        pos = {e["index"]: i for i, e in enumerate(self.folder.episodes)}
        val = [pos[ep] for ep in splits[val_name] if ep in pos]
        train_eps = splits.get("train")
        train = [pos[ep] for ep in train_eps if ep in pos] if train_eps else [i for i in pos.values() if i not in set(val)]
        return train, val

    def make_dataset(self, ids: list[int], train: bool) -> LeRobotEpisodes:
        codes = None
        if self.codes is not None:
            tasks, order = self.task_strings(), self.distinct_tasks
            codes = {j: self.codes[order.index(tasks[i])] for j, i in enumerate(ids)}
        return LeRobotEpisodes(self.folder, [self.folder.episodes[i] for i in ids], self.vectors, self.camera_map,
                               self.action_key, self.image_size, codes, self.frame_cache)

    def compute_stats(self, train_ids: list[int]) -> dict[str, dict[str, torch.Tensor]]:
        if self.stats_mode == "recompute":
            return super().compute_stats(train_ids)
        raw = self.folder.stats()
        out: dict[str, dict[str, torch.Tensor]] = {}
        for name, (key, a, b) in [("action", (self.action_key, 0, self.action_dim)), *self.vectors.items()]:
            if key not in raw:
                raise KeyError(f"{self.folder.root}/meta/stats.json: no statistics for {key!r}; use stats: recompute")
            out[name] = {s: torch.tensor(np.asarray(v, np.float64).reshape(-1)[a:b], dtype=torch.float32)
                         for s, v in raw[key].items()}
        if self.codes is not None:  # the task code is not in LeRobot's statistics: from the training episodes
            out[TASK_KEY] = stats_from_arrays([{TASK_KEY: self.codes}])[TASK_KEY]
        return out

    # ---------------------------------------------------------------------------------------------- rollouts
    def env_factory(self, task: int | None = None) -> Callable[..., Any] | None:
        """The environment of ``env``'s data module, else of the one an exported dataset came from
        (``meta/mtil.json``), else None."""
        src = self.env_spec or self.folder.mtil.get("source") or {}
        if "class_path" not in src:
            return None
        source = instantiate(src, "data.init_args.env" if self.env_spec else f"{self.folder.root / MTIL_META}: source")
        k = self.task_index if task is None else task
        k = 0 if k is None else k
        names = list(getattr(source, "task_names", []) or [])
        if self.distinct_tasks and len(names) > 1 and self.task_names[k] in names:  # that task's environment
            inner = source.env_factory(task=names.index(self.task_names[k]))
        else:
            inner = source.env_factory()
        if inner is None or self.codes is None:
            return inner
        return WithTaskCode(inner, self.codes[k])  # this dataset's code for the task (replaces the source's)

    def env_hint(self) -> str:
        return (f"{self.folder.root} records no simulator (only datasets written by `python -m mtil export-lerobot` "
                "do, in meta/mtil.json): name one with data.init_args.env (a data module whose environment matches "
                "the data, with data.init_args.rename mapping the features to its observation names), or train "
                "without the rollout callback")

    def splits(self) -> tuple[list[int], list[int]]:
        """The base's split, narrowed to the selected task's episodes (``select_task``)."""
        train, val = super().splits()
        if self.task_index is None:
            return train, val
        name, tasks = self.distinct_tasks[self.task_index], self.task_strings()
        return [i for i in train if tasks[i] == name], [i for i in val if tasks[i] == name]


# ------------------------------------------------------------------------------------------------- writing
def env_fps(dm: TrajectoryDataModule) -> float | None:
    """The control rate of a data module's environment (its class's ``metadata["render_fps"]``), without making
    one; None when it has none or cannot tell."""
    try:
        factory = dm.env_factory()
    except Exception:  # noqa: BLE001 - no environment is a fine answer here
        return None
    target = getattr(factory, "func", factory)
    fps = (getattr(target, "metadata", None) or {}).get("render_fps")
    return float(fps) if fps else None


def _feature_parts(spec: Mapping[str, Sequence[int]]) -> dict[str, list[tuple[str, int]]]:
    """LeRobot feature -> the project observations it holds, in order: the robot's vectors concatenated into
    ``observation.state``, the scene's (``env_state``, robomimic's ``object``) into
    ``observation.environment_state``, each camera as ``observation.images.<name>``; the task code is left out
    (the task is the episode's task string)."""
    parts: dict[str, list[tuple[str, int]]] = {}
    for name, shape in spec.items():
        if name == TASK_KEY:
            continue
        if len(shape) == 3:
            parts[IMAGES + name] = [(name, 3)]
        elif len(shape) == 1:
            parts.setdefault(ENV_STATE if name in ENV_STATE_NAMES else STATE, []).append((name, int(shape[0])))
        else:
            raise ValueError(f"export-lerobot: observation {name!r} has shape {list(shape)}; only vectors and cameras export")
    return dict(sorted(parts.items(), key=lambda kv: (not kv[0] == STATE, not kv[0] == ENV_STATE, kv[0])))


def _fixed_list(values: np.ndarray) -> Any:
    import pyarrow as pa

    v = np.ascontiguousarray(values, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), pa.float32()), int(v.shape[1]))


def _stat_lists(stats: Mapping[str, np.ndarray], count: int) -> dict[str, Any]:
    return {s: np.asarray(stats[s], np.float64).tolist() for s in ("min", "max", "mean", "std")} | {"count": [int(count)]}


def _image_stats(frames: np.ndarray, max_frames: int = 100, max_side: int = 160) -> dict[str, np.ndarray]:
    """Per-channel statistics of (T, H, W, 3) uint8 frames in [0, 1], shaped (3, 1, 1) as LeRobot stores them,
    from up to ``max_frames`` evenly spaced frames subsampled to about ``max_side`` pixels (as LeRobot samples
    them: the statistics of a 480x640 episode from every pixel would take gigabytes)."""
    step_t = max(1, -(-len(frames) // max_frames))
    step_px = max(1, max(frames.shape[1:3]) // max_side)
    x = frames[::step_t, ::step_px, ::step_px].reshape(-1, 3).astype(np.float32) / 255.0
    mean = x.mean(0, dtype=np.float64)
    std = np.sqrt(np.maximum((np.square(x, dtype=np.float64)).mean(0) - mean**2, 0.0))
    return {s: v.reshape(3, 1, 1) for s, v in (("min", x.min(0).astype(np.float64)), ("max", x.max(0).astype(np.float64)),
                                               ("mean", mean), ("std", std))}


class _Video:
    """One mp4 being written: frames appended episode after episode, presentation times frame_count / fps."""

    def __init__(self, path: Path, fps: float, codec: str, gop: int, crf: int, height: int, width: int) -> None:
        import av
        from fractions import Fraction

        if height % 2 or width % 2:
            raise ValueError(f"export-lerobot: camera frames {height}x{width} cannot be encoded as yuv420p (odd size); "
                             "set data.init_args.image_size to an even size")
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration to stderr otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.count, self.bytes = path, 0, 0
        self.rate = Fraction(fps).limit_denominator(1000)
        self.container = av.open(str(path), "w")
        options = {"g": str(gop), "crf": str(crf)} | ({"preset": "8"} if codec == "libsvtav1" else {"preset": "fast"})
        self.stream = self.container.add_stream(codec, rate=self.rate, options=options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"

    def add(self, frames: np.ndarray) -> None:
        import av

        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts, frame.time_base = self.count, 1 / self.rate
            for packet in self.stream.encode(frame):
                self.bytes += packet.size
                self.container.mux(packet)
            self.count += 1

    def size(self) -> int:
        """Bytes encoded so far (the encoder holds back a few frames, so this trails the frames added)."""
        return self.bytes

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def export_lerobot(dm: TrajectoryDataModule, out: str | Path, version: Literal["v3.0", "v2.1"] = "v3.0",
                   fps: float | None = None, vcodec: str = "av1", gop: int = 2, crf: int = 30,
                   source: Mapping[str, Any] | None = None, robot_type: str | None = None,
                   data_file_mb: float = 100.0, video_file_mb: float = 200.0) -> dict[str, Any]:
    """Write the training and validation trajectories of ``dm`` as a LeRobot dataset (returns its info.json).

    Training episodes come first, then validation ones, and info.json's splits say so. Vectors go to parquet
    (pyarrow), cameras to mp4 (PyAV; ``vcodec`` ``av1`` as LeRobot records by default, or ``h264``; key frames
    every ``gop`` frames). v3.0 packs episodes into files of up to ``data_file_mb`` / ``video_file_mb``; v2.1
    writes one parquet and one mp4 per episode. The folder appears complete or not at all (written under a
    temporary name, then renamed). ``source`` ({"class_path", "init_args"}) is recorded in ``meta/mtil.json`` so
    that rollouts rebuild the data module's environment.
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    if version not in ("v3.0", "v2.1"):
        raise ValueError(f"export-lerobot: version must be v3.0 or v2.1, got {version!r}")
    codec = CODECS.get(vcodec, vcodec)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} already exists and is not an empty directory; choose another --out or remove it")
    dm.prepare_data()
    dm.setup("fit")
    fps = float(fps or env_fps(dm) or 0)
    if fps <= 0:
        raise ValueError(f"export-lerobot: {type(dm).__name__} does not say its control rate; pass --fps")
    spec = dm.obs_spec
    parts = _feature_parts(spec)
    cams = {k: p[0][0] for k, p in parts.items() if k.startswith(IMAGES)}
    vec = {k: p for k, p in parts.items() if not k.startswith(IMAGES)}
    action_dim = int(dm.action_dim)
    names = list(getattr(dm, "task_names", None) or [type(dm).__name__])
    codes = getattr(dm, "codes", None)
    splits = [("train", dm.train_set), ("val", dm.val_set)]
    total = sum(len(ds) for _, ds in splits if ds is not None)

    features: dict[str, Any] = {"action": {"dtype": "float32", "shape": [action_dim], "names": [f"action_{i}" for i in range(action_dim)]}}
    for key, ps in vec.items():
        features[key] = {"dtype": "float32", "shape": [sum(d for _, d in ps)],
                         "names": [f"{n}_{i}" for n, d in ps for i in range(d)]}
    for key, name in cams.items():
        _, h, w = spec[name]
        features[key] = {"dtype": "video", "shape": [int(h), int(w), 3], "names": ["height", "width", "channels"],
                         "info": {"video.height": int(h), "video.width": int(w), "video.codec": vcodec,
                                  "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                  "video.channels": 3, "has_audio": False}}
    for c in FRAME_COLUMNS:
        features[c] = {"dtype": "float32" if c == "timestamp" else "int64", "shape": [1], "names": None}

    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "meta").mkdir(parents=True)
    chunk_size = 1000
    v3 = version == "v3.0"
    data_tpl = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet" if v3 else \
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    video_tpl = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if v3 else \
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    task_ids: dict[str, int] = {}
    episodes: list[dict[str, Any]] = []
    all_stats: dict[str, list[tuple[dict[str, np.ndarray], int]]] = {}
    pending: list[Any] = []  # v3.0: episode tables of the data file being filled
    data_at = [0, 0]  # v3.0: (chunk, file) of the data file being filled
    videos: dict[str, tuple[_Video, list[int]]] = {}  # v3.0: camera -> (open file, its (chunk, file))
    frame_no, ep_no, n_train = 0, 0, 0

    def next_file(at: list[int]) -> list[int]:
        return [at[0] + 1, 0] if at[1] + 1 >= chunk_size else [at[0], at[1] + 1]

    def flush_data() -> None:
        if pending:
            path = tmp / data_tpl.format(chunk_index=data_at[0], file_index=data_at[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.concat_tables(pending), path)
            pending.clear()
            data_at[:] = next_file(data_at)

    try:
        bar = tqdm(total=total, desc=f"export-lerobot {version}", unit="episode")
        for split, dataset in splits:
            for i in range(len(dataset) if dataset is not None else 0):
                item = dataset[i]
                action = np.asarray(item[ACTION], np.float32)
                steps = len(action)
                obs = {k: (v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v)) for k, v in item[OBS].items()}
                task = names[0]
                if TASK_KEY in obs:  # the task code: the nearest of the module's codes, else a one-hot's index
                    code = np.asarray(obs[TASK_KEY][0], np.float64)
                    k = int(np.argmin(((np.asarray(codes) - code) ** 2).sum(1))) if codes is not None else int(np.argmax(code))
                    task = names[k] if k < len(names) else f"task {k}"
                tid = task_ids.setdefault(task, len(task_ids))
                cols: dict[str, Any] = {"action": _fixed_list(action)}
                ep_stats = {"action": (stats_from_arrays([{"a": action}])["a"], steps)}
                for key, ps in vec.items():
                    v = np.concatenate([obs[n].reshape(steps, -1).astype(np.float32) for n, _ in ps], 1)
                    cols[key] = _fixed_list(v)
                    ep_stats[key] = (stats_from_arrays([{"a": v}])["a"], steps)
                idx = np.arange(steps, dtype=np.int64)
                cols |= {"timestamp": pa.array((idx / fps).astype(np.float32)), "frame_index": pa.array(idx),
                         "episode_index": pa.array(np.full(steps, ep_no, np.int64)),
                         "index": pa.array(frame_no + idx), "task_index": pa.array(np.full(steps, tid, np.int64))}
                table = pa.table(cols)
                record: dict[str, Any] = {"episode_index": ep_no, "tasks": [task], "length": steps,
                                          "dataset_from_index": frame_no, "dataset_to_index": frame_no + steps}
                if v3:
                    record |= {"data/chunk_index": data_at[0], "data/file_index": data_at[1]}
                    pending.append(table)
                    if sum(t.nbytes for t in pending) >= data_file_mb * 1e6:
                        flush_data()
                else:
                    path = tmp / data_tpl.format(episode_chunk=ep_no // chunk_size, episode_index=ep_no)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    pq.write_table(table, path)
                for key, name in cams.items():
                    frames = np.ascontiguousarray(np.asarray(obs[name]).transpose(0, 2, 3, 1))  # (T, H, W, 3)
                    _, h, w = spec[name]
                    if v3:
                        if key not in videos:
                            videos[key] = (_Video(tmp / video_tpl.format(video_key=key, chunk_index=0, file_index=0), fps,
                                                  codec, gop, crf, h, w), [0, 0])
                        vid, at = videos[key]
                        start = vid.count / fps
                        vid.add(frames)
                        record |= {f"videos/{key}/chunk_index": at[0], f"videos/{key}/file_index": at[1],
                                   f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": vid.count / fps}
                        if vid.size() >= video_file_mb * 1e6:
                            vid.close()
                            at = next_file(at)
                            videos[key] = (_Video(tmp / video_tpl.format(video_key=key, chunk_index=at[0], file_index=at[1]),
                                                  fps, codec, gop, crf, h, w), at)
                    else:
                        vid = _Video(tmp / video_tpl.format(episode_chunk=ep_no // chunk_size, video_key=key,
                                                            episode_index=ep_no), fps, codec, gop, crf, h, w)
                        vid.add(frames)
                        vid.close()
                    ep_stats[key] = (_image_stats(frames), steps)
                for key, (s, n) in ep_stats.items():
                    all_stats.setdefault(key, []).append((s, n))
                record["stats"] = {k: _stat_lists(s, n) for k, (s, n) in ep_stats.items()}
                episodes.append(record)
                frame_no += steps
                ep_no += 1
                bar.update(1)
            if split == "train":
                n_train = ep_no
        bar.close()
        flush_data()
        for vid, _ in videos.values():
            if vid.count:
                vid.close()
            else:  # a file opened after the last roll-over, never written to
                vid.container.close()
                vid.path.unlink(missing_ok=True)

        # dataset statistics: counts-weighted over every episode
        stats = {}
        for key, per in all_stats.items():
            n = np.array([c for _, c in per], np.float64)
            mean = sum(w * s["mean"] for w, (s, _) in zip(n, per)) / n.sum()
            var = sum(w * (s["std"] ** 2 + (s["mean"] - mean) ** 2) for w, (s, _) in zip(n, per)) / n.sum()
            agg = {"min": np.min([s["min"] for s, _ in per], 0), "max": np.max([s["max"] for s, _ in per], 0),
                   "mean": mean, "std": np.sqrt(var)}
            stats[key] = _stat_lists(agg, int(n.sum()))
        tasks = sorted(task_ids, key=task_ids.get)
        split_info = {"train": f"0:{n_train}"} | ({"val": f"{n_train}:{ep_no}"} if ep_no > n_train else {})
        info = {"codebase_version": version, "robot_type": robot_type, "total_episodes": ep_no, "total_frames": frame_no,
                "total_tasks": len(tasks), "chunks_size": chunk_size, "fps": int(fps) if float(fps).is_integer() else fps,
                "splits": split_info, "data_path": data_tpl, "video_path": video_tpl if cams else None,
                "features": features}
        meta = tmp / "meta"
        if v3:
            info |= {"data_files_size_in_mb": int(data_file_mb), "video_files_size_in_mb": int(video_file_mb)}
            (meta / "stats.json").write_text(json.dumps(stats, indent=1))
            pd.DataFrame({"task_index": list(range(len(tasks)))}, index=pd.Index(tasks, name="task")).to_parquet(meta / "tasks.parquet")
            rows = []
            for r in episodes:
                row = {k: v for k, v in r.items() if k != "stats"}
                row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
                for key, s in r["stats"].items():
                    row |= {f"stats/{key}/{name}": np.asarray(v, np.float64).reshape(-1).tolist() for name, v in s.items()}
                rows.append(row)
            (meta / "episodes" / "chunk-000").mkdir(parents=True)
            pq.write_table(pa.Table.from_pylist(rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
        else:
            info |= {"total_chunks": -(-ep_no // chunk_size), "total_videos": ep_no * len(cams)}
            (meta / "episodes.jsonl").write_text("".join(json.dumps({"episode_index": r["episode_index"], "tasks": r["tasks"],
                                                                     "length": r["length"]}) + "\n" for r in episodes))
            (meta / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks)))
            (meta / "episodes_stats.jsonl").write_text("".join(json.dumps({"episode_index": r["episode_index"], "stats": r["stats"]}) + "\n"
                                                               for r in episodes))
        src = dict(source or {"class_path": f"{type(dm).__module__}.{type(dm).__qualname__}",  # its saved arguments
                              "init_args": json.loads(json.dumps(dict(getattr(dm, "hparams", {}) or {}), default=str))})
        (meta / "mtil.json").write_text(json.dumps({"format": MTIL_FORMAT, "source": src,
                                                    "parts": {k: [list(p) for p in ps] for k, ps in parts.items()}}, indent=1))
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
    finally:
        for vid, _ in videos.values():
            try:
                vid.container.close()
            except Exception:  # noqa: BLE001 - already closed
                pass
        shutil.rmtree(tmp, ignore_errors=True)
    return info
