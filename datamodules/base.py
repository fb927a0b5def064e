"""``TrajectoryDataModule``: whole trajectories of any format into the common padded batches (``mtil.batch``).

The base owns what every format shares: the train/validation split (the data's own filter keys when it has
them, else a seeded split by trajectory), the normalisation statistics (training split only; they end up in
the policy and its checkpoints), the loaders, ``obs_spec`` (one rule for what is a camera), task selection and
the generation hook. A format adds a reader (``datamodules.episodes``, ``datamodules.demos``,
``datamodules.shards``) and a subclass that answers four questions:

    stored_shapes()      {key: per-step shape as stored}, action dim  (cameras stored (H, W, 3))
    trajectory_ids()     every trajectory of the selected task(s), in a fixed order
    filter_split()       (train ids, val ids) from filter keys in the data, or None
    make_dataset(ids)    a Dataset of those trajectories (items as ``mtil.batch`` describes)

Data that a scripted expert can make is made in ``generate()``, which ``prepare_data`` calls when
``data_ready()`` says the data is missing; ``setup`` never generates (missing data is an error there, naming
the path).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from mtil.batch import (ACTION, ACTION_VALID, INDEX, OBS, STEP, TRAJECTORY, WindowSpec, collate_windows,
                        pad_trajectories)
from datamodules.sampling import TrajectoryBatchSampler

Stats = dict[str, dict[str, torch.Tensor]]


def is_camera(shape: Sequence[int]) -> bool:
    """The one rule for "is this key a camera": a stored per-step shape (H, W, 3)."""
    return len(shape) == 3 and int(shape[-1]) == 3


def policy_shape(stored: Sequence[int], image_size: Sequence[int] | None = None) -> list[int]:
    """Per-step shape the policy receives: (D,) vectors as stored, cameras (3, H, W), resized to ``image_size``."""
    if is_camera(stored):
        h, w = image_size or stored[:2]
        return [3, int(h), int(w)]
    return [int(d) for d in stored]


def split_ids(ids: Sequence[Any], val_fraction: float, seed: int) -> tuple[list[Any], list[Any]]:
    """A seeded split by trajectory: ``round(n * val_fraction)`` held out, at least one when the fraction is
    positive and there are two or more, never all of them; both parts keep the order of ``ids``."""
    n = len(ids)
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n > 1:
        n_val = min(max(n_val, 1), n - 1)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed)).tolist()
    return [ids[i] for i in sorted(perm[n_val:])], [ids[i] for i in sorted(perm[:n_val])]


def instantiate(spec: Mapping[str, Any], where: str = "") -> Any:
    """An object from ``{"class_path": "pkg.mod.Class", "init_args": {...}}`` (the LightningCLI form)."""
    if "class_path" not in spec:
        raise ValueError(f"{where}: expected {{'class_path': ..., 'init_args': ...}}, got {dict(spec)}")
    module, _, name = spec["class_path"].rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{where}: cannot import {spec['class_path']!r} ({e})") from e
    return cls(**dict(spec.get("init_args") or {}))


def stats_from_arrays(episodes: Iterable[Mapping[str, np.ndarray]]) -> Stats:
    """Per-dimension mean, std, min and max over every step of every episode, for each key of the (T, D) arrays
    given (min and max serve range normalisation, e.g. Diffusion Policy's actions in [-1, 1])."""
    sums: dict[str, np.ndarray] = {}
    sqs: dict[str, np.ndarray] = {}
    lows: dict[str, np.ndarray] = {}
    highs: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for arrays in episodes:
        for k, v in arrays.items():
            v64 = np.asarray(v, np.float64)
            sums[k] = sums.get(k, 0.0) + v64.sum(0)
            sqs[k] = sqs.get(k, 0.0) + np.square(v64).sum(0)
            lows[k] = np.minimum(lows[k], v64.min(0)) if k in lows else v64.min(0)
            highs[k] = np.maximum(highs[k], v64.max(0)) if k in highs else v64.max(0)
            counts[k] = counts.get(k, 0) + len(v64)
    stats = {}
    for k in sums:
        mean = sums[k] / counts[k]
        std = np.sqrt(np.maximum(sqs[k] / counts[k] - mean**2, 0.0))
        stats[k] = {name: torch.tensor(value, dtype=torch.float32)
                    for name, value in (("mean", mean), ("std", std), ("min", lows[k]), ("max", highs[k]))}
    return stats


def checked_arrays(dataset: Dataset, i: int, split: str) -> dict[str, np.ndarray]:
    """``dataset.lowdim_arrays(i)``, refused with the item's file (and demo) named when it cannot be read, has no
    steps, or holds a NaN or an infinity in its actions or observations."""
    where = dataset.describe(i) if hasattr(dataset, "describe") else f"{split} trajectory {i}"
    try:
        arrays = dataset.lowdim_arrays(i)
    except (KeyError, OSError, ValueError) as e:
        msg = e.args[0] if e.args else type(e).__name__
        if where.split(":")[0] in str(msg):  # the reader named the file already
            raise
        raise type(e)(f"{where}: {msg}") from e
    steps = len(arrays["action"])
    if steps == 0:
        raise ValueError(f"{where}: has 0 steps ({split} data); remove it or regenerate the data")
    for key, v in arrays.items():
        if len(v) != steps:
            raise ValueError(f"{where}: {key!r} has {len(v)} steps but the actions have {steps}")
        finite = np.isfinite(v)
        if not finite.all():
            step = int(np.argwhere(~finite)[0][0])
            raise ValueError(f"{where}: {key!r} holds {int((~finite).sum())} non-finite values (NaN or inf; the first "
                             f"at step {step}) in the {split} data; fix or drop this trajectory")
    return arrays


def dataset_stats(dataset: Dataset, split: str = "training") -> Stats:
    """Statistics of the action and every vector observation of a dataset whose items can be read without their
    images (``dataset.lowdim_arrays(i)`` -> {"action": (T, A), key: (T, D)}), every item checked on the way."""
    return stats_from_arrays(checked_arrays(dataset, i, split) for i in range(len(dataset)))


def check_dataset(dataset: Dataset | None, split: str = "validation") -> None:
    """The checks of ``checked_arrays`` on every item of a split whose statistics are not computed."""
    if dataset is not None and hasattr(dataset, "lowdim_arrays"):
        for i in range(len(dataset)):
            checked_arrays(dataset, i, split)


def resize_frames(frames: np.ndarray, size: Sequence[int] | None) -> torch.Tensor:
    """Stored (T, H, W, 3) uint8 frames -> (T, 3, h, w) uint8 (a view when not resized), resized (bilinear,
    antialiased) when ``size`` differs from (H, W)."""
    img = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
    if size is not None and tuple(img.shape[-2:]) != tuple(size):
        img = F.interpolate(img.float(), size=tuple(size), mode="bilinear", antialias=True, align_corners=False)
        img = img.round().clamp(0, 255).to(torch.uint8)
    return img


class PaddedBatches(Dataset):
    """A trajectory dataset whose batches are padded as their trajectories are read (``__getitems__``, which
    torch's fetcher calls with a batch's indices): each trajectory is copied into the batch and released before
    the next is read, so a worker holds one batch and one trajectory, not a batch's trajectories and their padded
    copy (for 8 image trajectories of 400 frames at 480x640: 3.3 GB instead of 5.9 GB per worker)."""

    def __init__(self, dataset: Dataset, lengths: Sequence[int]) -> None:
        self.dataset, self.lengths_ = dataset, [int(n) for n in lengths]

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> Any:
        return self.dataset[i]

    def __getitems__(self, indices: Sequence[int]) -> dict[str, Any]:
        return pad_trajectories((self.dataset[i] for i in indices), [self.lengths_[i] for i in indices])


def batch_as_is(batch: dict[str, Any]) -> dict[str, Any]:
    """The collate of ``PaddedBatches``: the batch is already padded."""
    return batch


def trajectory_loader(dataset: Dataset, batch_size: int, shuffle: bool, seed: int, num_workers: int,
                      bucket: bool = True, prefetch: int | None = None) -> DataLoader:
    """Whole-trajectory batches in the common padded layout, shuffled reproducibly per epoch, length-bucketed
    when ``bucket`` and the dataset can tell its lengths (``dataset.lengths()``; then batches are also padded
    as they are read: ``PaddedBatches``). ``prefetch``: batches each worker prepares ahead (torch's
    ``prefetch_factor``; None: torch's default, 2)."""
    lengths = dataset.lengths() if hasattr(dataset, "lengths") else None
    sampler = TrajectoryBatchSampler(len(dataset), batch_size, shuffle=shuffle, seed=seed, lengths=lengths if bucket else None)
    ahead = {"prefetch_factor": prefetch} if num_workers > 0 and prefetch else {}
    if lengths is not None:
        dataset, collate = PaddedBatches(dataset, lengths), batch_as_is
    else:
        collate = pad_trajectories
    return DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=num_workers,
                      persistent_workers=num_workers > 0, **ahead)


class WindowDataset(Dataset):
    """The windows of a trajectory dataset (``mtil.batch.WindowSpec``): item j is the window at step t of
    trajectory i for the j-th (i, t) pair. Vector-only trajectories are read once and kept in memory; for camera
    frames a dataset with ``read_steps(i, steps)`` (e.g. ``EpisodeDataset``) reads only the window's frames."""

    def __init__(self, dataset: Dataset, spec: WindowSpec) -> None:
        self.dataset, self.spec = dataset, spec
        lengths = dataset.lengths() if hasattr(dataset, "lengths") else [len(dataset[i][ACTION]) for i in range(len(dataset))]
        self.lengths_ = [int(n) for n in lengths]
        self.pairs = [(i, t) for i, n in enumerate(self.lengths_) for t in spec.steps(n)]
        self._cache: dict[int, dict[str, Any]] = {}
        self._vector_only: bool | None = None

    def __len__(self) -> int:
        return len(self.pairs)

    def _trajectory(self, i: int, obs_steps: np.ndarray) -> tuple[dict[str, Any], bool]:
        """(item, whether its observations are already just the window's steps)."""
        if i in self._cache:
            return self._cache[i], False
        if self._vector_only is False:  # camera frames: only the window's, where the dataset can read them alone
            return (self.dataset.read_steps(i, obs_steps), True) if hasattr(self.dataset, "read_steps") else (self.dataset[i], False)
        item = self.dataset[i]
        self._vector_only = all(torch.as_tensor(x).ndim <= 2 for x in item[OBS].values())
        if self._vector_only:
            self._cache[i] = item
        return item, False

    def __getitem__(self, j: int) -> dict[str, Any]:
        i, t = self.pairs[j]
        obs_idx, act_idx, valid = self.spec.indices(self.lengths_[i], t)
        item, windowed = self._trajectory(i, obs_idx)
        pick = (lambda x: x) if windowed else (lambda x: torch.as_tensor(x)[torch.from_numpy(obs_idx)])
        return {OBS: {k: pick(v) for k, v in item[OBS].items()}, ACTION: torch.as_tensor(item[ACTION])[torch.from_numpy(act_idx)],
                ACTION_VALID: torch.from_numpy(valid), INDEX: j, TRAJECTORY: int(item.get(INDEX, i)), STEP: t}


def window_loader(dataset: WindowDataset, shuffle: bool, seed: int, num_workers: int) -> DataLoader:
    """Window batches, shuffled reproducibly per epoch (the trajectory sampler without length bucketing)."""
    sampler = TrajectoryBatchSampler(len(dataset), dataset.spec.batch_size, shuffle=shuffle, seed=seed)
    return DataLoader(dataset, batch_sampler=sampler, collate_fn=collate_windows, num_workers=num_workers,
                      persistent_workers=num_workers > 0)


class TrajectoryDataModule(L.LightningDataModule):
    """
    Args:
        obs_keys: observation keys the policy receives (None: the subclass's default).
        image_size: (H, W) to resize camera frames to, or None to keep them.
        batch_size: trajectories per batch.
        val_fraction: share of trajectories held out for validation when the data has no filter keys.
        split_seed: seed of that split and of the per-epoch shuffling.
        num_workers: data-loader worker processes.
        bucket: group trajectories of similar length into batches (less padding).
        augment_noise: training-time Gaussian noise on the vector observations, in units of each dimension's
            standard deviation (0: none). Augmentation runs on the batch on the training device
            (``augment``), drawn from torch's global generator, so a resumed run repeats it exactly.
    """

    def __init__(self, obs_keys: Sequence[str] | None = None, image_size: Sequence[int] | None = None, batch_size: int = 16,
                 val_fraction: float = 0.1, split_seed: int = 0, num_workers: int = 0, bucket: bool = True,
                 augment_noise: float = 0.0) -> None:
        super().__init__()
        if not 0 <= val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.obs_keys_arg = list(obs_keys) if obs_keys is not None else None
        self.image_size = tuple(int(d) for d in image_size) if image_size else None
        self.batch_size, self.val_fraction, self.split_seed = batch_size, val_fraction, split_seed
        self.num_workers, self.bucket = num_workers, bucket
        if augment_noise < 0:
            raise ValueError(f"augment_noise must be >= 0, got {augment_noise}")
        self.augment_noise = float(augment_noise)
        self.task_index: int | None = None
        self.window_spec: WindowSpec | None = None  # set by a window-trained policy (``use_windows``)
        self.train_set: Dataset | None = None
        self.val_set: Dataset | None = None
        self.stats: Stats | None = None

    # ---------------------------------------------------------------------------------- what a format answers
    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        raise NotImplementedError

    def trajectory_ids(self) -> list[Any]:
        raise NotImplementedError

    def filter_split(self) -> tuple[list[Any], list[Any]] | None:
        return None

    def make_dataset(self, ids: list[Any], train: bool) -> Dataset:
        raise NotImplementedError

    def data_ready(self) -> bool:
        return True

    def generate(self) -> None:
        """Make the missing data (scripted demonstrations); formats that read only existing data raise."""
        raise FileNotFoundError(f"{type(self).__name__}: the data is missing and this data module cannot generate it")

    def env_factory(self, task: int | None = None) -> Callable[..., Any] | None:
        """A picklable ``(render_mode=None) -> gymnasium.Env`` matching this data for rollouts, or None."""
        return None

    def env_hint(self) -> str:
        """What configures this data module's rollout environment (said when it cannot start)."""
        return f"it is built from the data module's settings (data.init_args of {type(self).__name__})"

    # ----------------------------------------------------------------------------------------- what the data is
    @property
    def obs_keys(self) -> list[str]:
        """The configured keys, else every stored vector (no camera), sorted."""
        if self.obs_keys_arg is not None:
            return list(self.obs_keys_arg)
        return sorted(k for k, s in self.stored_shapes()[0].items() if not is_camera(s))

    def describe_source(self) -> str:
        return type(self).__name__

    @property
    def obs_spec(self) -> dict[str, list[int]]:
        """Per-step shape of each observation the policy receives: (D,) vectors, (3, H, W) cameras."""
        shapes, _ = self.stored_shapes()
        spec = {}
        for k in self.obs_keys:
            if k not in shapes:
                raise KeyError(f"{self.describe_source()}: unknown observation key {k!r} (has: {sorted(shapes)})")
            spec[k] = policy_shape(shapes[k], self.image_size)
        return {**spec, **self.extra_spec()}

    def extra_spec(self) -> dict[str, list[int]]:
        """Observations the data module adds to the stored ones (a task code)."""
        return {}

    @property
    def cameras(self) -> list[str]:
        shapes, _ = self.stored_shapes()
        return [k for k in self.obs_keys if k in shapes and is_camera(shapes[k])]

    @property
    def action_dim(self) -> int:
        return self.stored_shapes()[1]

    @property
    def cached_features(self) -> list[str]:
        """Cameras served as cached frozen-backbone features instead of frames (linked to ``model.cached_features``)."""
        return []

    # ------------------------------------------------------------------------------------------ task selection
    @property
    def num_tasks(self) -> int:
        return 1

    @property
    def task_names(self) -> list[str]:
        return [self.describe_source()]

    def select_task(self, task: int | None) -> None:
        """Serve only task ``task`` (None: all tasks); the next ``setup`` builds its datasets."""
        if task is not None and not 0 <= task < self.num_tasks:
            raise ValueError(f"task {task} out of range (0..{self.num_tasks - 1})")
        self.task_index = task
        self.train_set = self.val_set = None

    # --------------------------------------------------------------------------------------------- lifecycle
    def prepare_data(self) -> None:
        if not self.data_ready():
            self.generate()

    def splits(self) -> tuple[list[Any], list[Any]]:
        found = self.filter_split()
        return found if found is not None else split_ids(self.trajectory_ids(), self.val_fraction, self.split_seed)

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        _ = self.obs_spec  # validates the configured keys against the data
        train, val = self.splits()
        self.train_set, self.val_set = self.make_dataset(train, True), self.make_dataset(val, False)
        check_dataset(self.val_set)
        if self.stats is None:
            self.stats = self.compute_stats(train)

    def compute_stats(self, train_ids: list[Any]) -> Stats:
        return dataset_stats(self.make_dataset(train_ids, False))

    # ------------------------------------------------------------------------------------------ augmentation
    def on_after_batch_transfer(self, batch: dict[str, Any], dataloader_idx: int) -> dict[str, Any]:
        trainer = getattr(self, "trainer", None)
        if trainer is not None and trainer.training:
            batch = self.augment(batch)
        return batch

    def augment(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Training batches only, on the device: ``augment_noise`` on the vector observations (subclasses add
        their own, e.g. ACT's random shift of camera frames)."""
        if self.augment_noise > 0 and self.stats:
            obs = batch[OBS]
            for key, x in obs.items():
                if key in self.stats and x.is_floating_point() and x.ndim == 3:
                    std = self.stats[key]["std"].to(x.device, x.dtype)
                    obs[key] = x + self.augment_noise * std * torch.randn_like(x)
        return batch

    def use_windows(self, spec: WindowSpec | None) -> None:
        """Serve windows of the trajectories (``mtil.batch.WindowSpec``) instead of whole trajectories: called by
        the module of a window-trained policy (ACT, Diffusion Policy) at set-up, so a config only names the
        policy. ``batch_size`` then counts windows (``spec.batch_size``)."""
        self.window_spec = spec

    def _loader(self, dataset: Dataset | None, shuffle: bool) -> DataLoader:
        assert dataset is not None, "setup() first"
        if self.window_spec is not None:
            return window_loader(WindowDataset(dataset, self.window_spec), shuffle, self.split_seed, self.num_workers)
        return trajectory_loader(dataset, self.batch_size, shuffle, self.split_seed, self.num_workers, self.bucket,
                                 prefetch=self.batches_ahead(dataset))

    def batches_ahead(self, dataset: Dataset | None) -> int | None:
        """Batches each worker prepares ahead for ``dataset``'s trajectory loader: 1 when they carry camera frames
        (a batch of whole image trajectories can take GBs), else None (torch's default, 2)."""
        frames = any(len(shape) == 3 for shape in self.obs_spec.values()) and not getattr(dataset, "feature_dirs", None)
        return 1 if frames else None

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader:
        return self.val_dataloader()
