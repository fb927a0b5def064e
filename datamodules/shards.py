"""WebDataset trajectory shards: one whole trajectory per sample, streamed from local disk or any URL.

Layout of a shard directory (``python -m mtil export-shards``):

    index.json            format, obs_spec, action_dim, the source data module, and per split the shards with
                          their trajectory count, lengths and size: {"splits": {"train": [{"name", "count",
                          "lengths", "bytes"}], "val": [...]}}
    stats.json            normalisation statistics of the training split {key: {"mean": [...], "std": [...]}}
    train-000000.tar ...  samples: ``<key>.action.npy`` (T, A), ``<key>.obs.<name>.npy`` (T, ...), ``<key>.meta.json``
    val-000000.tar ...    ({"index": position in the split, "length": T, "source": where it came from})

Reading splits work across DDP ranks and data-loader workers by whole shards (each (rank, worker) slot reads its
own shards, balanced by trajectory count), so no trajectory is read twice in an epoch. DDP needs every rank to
take the same number of steps, so in training each slot yields the same number of full batches and the few
trajectories beyond that are left for that epoch (different ones each epoch, as the shards are reshuffled).
"""

from __future__ import annotations

import io
import itertools
import json
import os
import random
import shutil
import tarfile
import warnings
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, Sampler
from tqdm import tqdm
from webdataset.tariterators import group_by_keys

from datamodules.base import TrajectoryDataModule, instantiate
from mtil.batch import ACTION, INDEX, OBS, pad_trajectories
from datamodules.sampling import bucket_batches, num_batches

FORMAT = "mtil-trajectory-shards/1"
SPLITS = ("train", "val")


# ------------------------------------------------------------------------------------------------- writing
def _numpy(x: Any) -> np.ndarray:
    return x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def export_shards(dm: L.LightningDataModule, out: str | Path, shard_size: int = 64,
                  source: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Write the training and validation trajectories of ``dm`` (after its ``prepare_data``/``setup``) as shards.

    The directory appears complete or not at all: it is written under a temporary name and renamed.
    ``source`` ({"class_path", "init_args"}) records the data module, so rollouts can rebuild its environment.
    """
    import webdataset as wds

    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} already exists and is not an empty directory; choose another --out or remove it")
    dm.prepare_data()
    dm.setup("fit")
    stats = getattr(dm, "stats", None)
    if stats is None:
        raise ValueError(f"{type(dm).__name__} has no normalisation statistics after setup(); cannot export")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    index: dict[str, Any] = {"format": FORMAT, "obs_spec": dm.obs_spec, "action_dim": int(dm.action_dim),
                             "source": dict(source or {"class_path": f"{type(dm).__module__}.{type(dm).__qualname__}"}),
                             "shard_size": shard_size, "splits": {}}
    try:
        for split in SPLITS:
            dataset = dm.train_set if split == "train" else dm.val_set
            shards: list[dict[str, Any]] = []
            index["splits"][split] = shards
            if dataset is None:
                continue
            describe = getattr(dataset, "describe", None)
            for i in tqdm(range(len(dataset)), desc=f"shards/{split}", unit="trajectory"):
                if i % shard_size == 0:
                    name = f"{split}-{len(shards):06d}.tar"
                    shards.append({"name": name, "count": 0, "lengths": []})
                    writer = wds.TarWriter(str(tmp / name))
                item = dataset[i]
                length = int(len(item[ACTION]))
                sample = {"__key__": f"{split}_{i:08d}", "action.npy": _numpy(item[ACTION]).astype(np.float32),
                          "meta.json": {"index": i, "length": length, "source": describe(i) if describe else str(i)}}
                for k, v in item[OBS].items():
                    sample[f"obs.{k}.npy"] = _numpy(v)
                writer.write(sample)
                shards[-1]["count"] += 1
                shards[-1]["lengths"].append(length)
                if shards[-1]["count"] == shard_size or i == len(dataset) - 1:
                    writer.close()
                    shards[-1]["bytes"] = (tmp / shards[-1]["name"]).stat().st_size
        (tmp / "stats.json").write_text(json.dumps({k: {s: v[s].tolist() for s in ("mean", "std")} for k, v in stats.items()}))
        (tmp / "index.json").write_text(json.dumps(index, indent=1))
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return index


# ------------------------------------------------------------------------------------------------- reading
def read_url(url: str) -> bytes:
    """Bytes of a local path or of anything webdataset's ``gopen`` opens (http(s), pipe:, ...)."""
    from webdataset.gopen import gopen

    if "://" not in url and not url.startswith("pipe:"):
        p = Path(url)
        if not p.is_file():
            raise FileNotFoundError(f"shard index {url!r} does not exist (export shards with `python -m mtil export-shards`)")
        return p.read_bytes()
    with gopen(url, "rb") as f:
        return f.read()


def is_local(url: str) -> bool:
    return "://" not in url and not url.startswith("pipe:") or url.startswith("file://")


def local_tar_members(shards: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """The members of local tar shards as webdataset's ``{"fname", "data", "__url__"}`` records. webdataset
    reads tars as streams in 10 KB blocks (it must, for URLs); a seekable file reads a 100 MB image trajectory
    in one call (1.5x faster here on ACT image trajectories)."""
    for shard in shards:
        url = shard["url"]
        with tarfile.open(url[len("file://"):] if url.startswith("file://") else url, "r:") as tar:
            for member in tar:
                if member.isfile():
                    yield {"fname": member.name, "data": tar.extractfile(member).read(), "__url__": url}


def npy_tensor(data: bytes) -> torch.Tensor:
    """A tensor over the bytes of a ``.npy`` file without copying them (``np.load`` would copy an image
    trajectory of ~100 MB once more). Read-only: the padded batch copies it anyway."""
    f = io.BytesIO(data)
    version = np.lib.format.read_magic(f)
    read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}.get(version)
    shape, fortran, dtype = read_header(f) if read_header else ((), True, np.dtype(object))
    if fortran or dtype.hasobject:  # rare layouts (and newer header versions): numpy reads them
        return torch.from_numpy(np.load(io.BytesIO(data), allow_pickle=False).copy())
    with warnings.catch_warnings():  # torch warns that the buffer is not writable; nothing writes to it
        warnings.simplefilter("ignore", UserWarning)
        flat = torch.frombuffer(data, dtype=torch.from_numpy(np.empty(0, dtype)).dtype, offset=f.tell(),
                                count=int(np.prod(shape, dtype=np.int64)))
    return flat.reshape(shape)


def assign_shards(counts: list[int], slots: int, generator: torch.Generator | None) -> list[list[int]]:
    """Shard indices per slot, balanced by trajectory count (greedy, largest first, in a per-epoch random order)."""
    order = torch.randperm(len(counts), generator=generator).tolist() if generator is not None else list(range(len(counts)))
    order.sort(key=lambda i: -counts[i])  # stable: equal counts keep the random order
    load = [0] * slots
    out: list[list[int]] = [[] for _ in range(slots)]
    for i in order:
        s = min(range(slots), key=lambda j: (load[j], j))
        out[s].append(i)
        load[s] += counts[i]
    return out


class ShardStream(IterableDataset):
    """Padded batches of whole trajectories from shards, this (rank, worker)'s share of them.

    Args:
        urls, counts, lengths: the split's shards with their trajectory counts and lengths (from index.json).
        rank, world, num_workers: where this reader sits; its slots are rank * num_workers + worker.
        batch_size, shuffle, seed, buffer: per-epoch shard order and a sample shuffle buffer, from (seed, epoch).
        bucket, bucket_pool: length-bucketed batches (``datamodules.sampling.bucket_batches``).
        equalize: every slot yields the same number of full batches (training under DDP).
    """

    def __init__(self, urls: list[str], counts: list[int], batch_size: int, shuffle: bool, seed: int = 0,
                 buffer: int = 16, bucket: bool = True, bucket_pool: int = 16, rank: int = 0, world: int = 1,
                 num_workers: int = 0, equalize: bool = False) -> None:
        self.urls, self.counts = urls, counts
        self.batch_size, self.shuffle, self.seed, self.buffer = batch_size, shuffle, seed, buffer
        self.bucket, self.bucket_pool = bucket, bucket_pool
        self.rank, self.world, self.num_workers = rank, world, max(num_workers, 1)
        self.equalize = equalize and world > 1
        self.epoch = 0
        slots = world * self.num_workers
        if self.equalize and len(urls) < slots:
            raise ValueError(f"{len(urls)} training shards for {slots} readers ({world} ranks x {self.num_workers} "
                             "workers): every reader needs a shard; export with a smaller --shard-size")

    def _plan(self) -> tuple[list[list[int]], int | None]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch) if self.shuffle else None
        plan = assign_shards(self.counts, self.world * self.num_workers, g)
        budget = None
        if self.equalize:
            budget = min(sum(self.counts[i] for i in shards) for shards in plan) // self.batch_size
        return plan, budget

    def __len__(self) -> int:
        plan, budget = self._plan()
        mine = plan[self.rank * self.num_workers : (self.rank + 1) * self.num_workers]
        if budget is not None:
            return budget * len(mine)
        return sum(num_batches(sum(self.counts[i] for i in s), self.batch_size, False) for s in mine)

    def _samples(self, shards: list[int], rng: random.Random) -> Iterator[dict[str, Any]]:
        import webdataset as wds

        urls = [self.urls[i] for i in shards]
        if all(is_local(u) for u in urls):  # seekable reads: one call per member instead of 10 KB blocks
            stages: list[Any] = [wds.SimpleShardList(urls), local_tar_members, wds.filters.pipelinefilter(group_by_keys)()]
        else:
            stages = [wds.SimpleShardList(urls), wds.tarfile_to_samples()]
        if self.shuffle and self.buffer > 1:
            stages.append(wds.shuffle(self.buffer, initial=self.buffer, rng=rng))
        for s in wds.DataPipeline(*stages):
            obs = {k[4:-4]: npy_tensor(v) for k, v in s.items() if k.startswith("obs.") and k.endswith(".npy")}
            meta = json.loads(s["meta.json"])
            yield {OBS: obs, ACTION: npy_tensor(s["action.npy"]).float(), INDEX: int(meta["index"])}

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        if workers != self.num_workers:
            raise RuntimeError(f"ShardStream was set up for {self.num_workers} workers but runs in {workers}")
        slot = self.rank * self.num_workers + worker
        plan, budget = self._plan()
        rng = random.Random(self.seed * 1_000_003 + self.epoch * 1009 + slot)
        g = torch.Generator().manual_seed(rng.randrange(2**62)) if self.shuffle else None
        length = (lambda it: len(it[ACTION])) if self.bucket else None
        batches = bucket_batches(self._samples(plan[slot], rng), length, self.batch_size, self.bucket_pool, g,
                                 drop_last=budget is not None)
        for batch in itertools.islice(batches, budget):
            yield pad_trajectories(batch)


class StreamEpoch(Sampler[None]):
    """Stands in for the index-less sampler of a DataLoader over an IterableDataset, so that Lightning's per-epoch
    ``dataloader.sampler.set_epoch(e)`` reaches the stream (and, through pickling, its worker processes)."""

    def __init__(self, stream: ShardStream) -> None:
        self.stream = stream

    def set_epoch(self, epoch: int) -> None:
        self.stream.epoch = epoch

    def __iter__(self) -> Iterator[None]:
        return itertools.repeat(None)


class ShardDataModule(TrajectoryDataModule):
    """Trajectory shards written by ``python -m mtil export-shards``, streamed with webdataset.

    Args:
        path: the shard directory, or a URL prefix (``https://host/shards``).
        url_template: a shard URL with ``{name}`` for the file name, for other schemes
            (``pipe:aws s3 cp s3://bucket/shards/{name} -``); default ``{path}/{name}``.
        batch_size: trajectories per batch.
        shuffle_buffer: trajectories held for shuffling within the shards read by one worker (memory: this many
            whole trajectories; shards are reshuffled every epoch anyway).
        bucket, bucket_pool: length-bucketed batches.
        num_workers: data-loader workers per rank (each reads its own shards).
        seed: shard order and shuffling per epoch.
    """

    def __init__(self, path: str = "data/shards", url_template: str | None = None, batch_size: int = 16,
                 shuffle_buffer: int = 16, bucket: bool = True, bucket_pool: int = 16, num_workers: int = 0, seed: int = 0) -> None:
        super().__init__(None, None, batch_size, 0.0, seed, num_workers, bucket)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        self.path = path
        self.url_template = url_template or (path.rstrip("/") + "/{name}")
        if "{name}" not in self.url_template:
            raise ValueError(f"url_template must contain '{{name}}', got {self.url_template!r}")
        self.batch_size, self.shuffle_buffer, self.bucket, self.bucket_pool = batch_size, shuffle_buffer, bucket, bucket_pool
        self.num_workers, self.seed = num_workers, seed
        self._index: dict[str, Any] | None = None
        self.stats: dict[str, dict[str, torch.Tensor]] | None = None

    def url(self, name: str) -> str:
        return self.url_template.format(name=name)

    @property
    def index(self) -> dict[str, Any]:
        if self._index is None:
            url = self.url("index.json")
            try:
                index = json.loads(read_url(url))
            except json.JSONDecodeError as e:
                raise ValueError(f"{url}: not valid JSON ({e})") from e
            if index.get("format") != FORMAT:
                raise ValueError(f"{url}: format {index.get('format')!r}, expected {FORMAT!r}")
            self._index = index
        return self._index

    @property
    def obs_spec(self) -> dict[str, list[int]]:
        return {k: list(v) for k, v in self.index["obs_spec"].items()}

    @property
    def action_dim(self) -> int:
        return int(self.index["action_dim"])

    def lengths(self, split: str) -> list[int]:
        return [n for s in self.index["splits"][split] for n in s["lengths"]]

    def describe_source(self) -> str:
        return self.url("index.json")

    def env_factory(self, task: int | None = None) -> Callable[..., Any] | None:
        """The environment of the data module the shards came from (rebuilt from its recorded arguments)."""
        src = self.index.get("source") or {}
        if "class_path" not in src:
            return None
        return instantiate(src, f"{self.url('index.json')}: source").env_factory()

    def setup(self, stage: str | None = None) -> None:
        if self.stats is None:
            raw = json.loads(read_url(self.url("stats.json")))
            self.stats = {k: {s: torch.tensor(v[s], dtype=torch.float32) for s in ("mean", "std")} for k, v in raw.items()}

    def _where(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is not None:
            return trainer.global_rank, trainer.world_size
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _stream(self, split: str, train: bool) -> DataLoader:
        shards = self.index["splits"].get(split) or []
        if not shards:
            raise ValueError(f"{self.url('index.json')}: no {split!r} shards")
        rank, world = self._where()
        if not train and len(shards) < world:
            raise ValueError(f"{self.url('index.json')}: {len(shards)} {split!r} shards for {world} ranks; every rank "
                             "needs one (export with a smaller --shard-size)")
        stream = ShardStream([self.url(s["name"]) for s in shards], [int(s["count"]) for s in shards], self.batch_size,
                             shuffle=train, seed=self.seed, buffer=self.shuffle_buffer, bucket=self.bucket,
                             bucket_pool=self.bucket_pool, rank=rank, world=world, num_workers=self.num_workers,
                             equalize=train)
        loader = DataLoader(stream, batch_size=None, num_workers=self.num_workers, persistent_workers=False)
        object.__setattr__(loader, "sampler", StreamEpoch(stream))  # DataLoader forbids setting it after __init__
        return loader

    def use_windows(self, spec) -> None:
        if spec is not None:
            raise ValueError("ShardDataModule streams whole trajectories; a window-trained policy (ACT, Diffusion "
                             "Policy) needs the trajectory files' own data module (e.g. datamodules.act.ACTDataModule)")

    def train_dataloader(self) -> DataLoader:
        return self._stream("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._stream("val", False)
