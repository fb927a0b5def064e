"""WebDataset shards: export, streaming reads split by rank and worker, training on them, and DDP on CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from conftest import REPO, mlflow_client, tiny_fit_args
from mtil.batch import ACTION, INDEX, LENGTH, OBS
from datamodules.memory import MemoryDataModule
from datamodules.shards import ShardDataModule, ShardStream, assign_shards, export_shards
from mtil.cli import cli_main, main

MEMORY = dict(task="cue", delay=4, num_episodes=30, val_fraction=0.2, batch_size=4)


def source_dm(workdir: Path) -> MemoryDataModule:
    return MemoryDataModule(data_dir=str(workdir / "episodes"), **MEMORY)


def exported(workdir: Path, shard_size: int = 4) -> tuple[MemoryDataModule, Path]:
    dm = source_dm(workdir)
    out = workdir / "shards"
    export_shards(dm, out, shard_size)
    return dm, out


def trajectories(loader) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for batch in loader:
        for b, i in enumerate(batch[INDEX].tolist()):
            n = int(batch[LENGTH][b])
            assert i not in out, f"trajectory {i} twice in one epoch"
            out[i] = (batch[OBS]["state"][b, :n].numpy(), batch[ACTION][b, :n].numpy())
    return out


def test_export_writes_index_stats_and_the_same_trajectories(workdir):
    dm, out = exported(workdir)
    index = json.loads((out / "index.json").read_text())
    assert [s["count"] for s in index["splits"]["train"]] == [4] * 6 and [s["count"] for s in index["splits"]["val"]] == [4, 2]
    assert index["obs_spec"] == dm.obs_spec and index["action_dim"] == dm.action_dim
    assert index["source"]["class_path"] == "datamodules.memory.MemoryDataModule"
    assert all((out / s["name"]).stat().st_size == s["bytes"] for s in index["splits"]["train"])

    shards = ShardDataModule(str(out), batch_size=4)
    shards.setup("fit")
    for k in dm.stats:
        assert torch.equal(shards.stats[k]["mean"], dm.stats[k]["mean"]) and torch.equal(shards.stats[k]["std"], dm.stats[k]["std"])
    assert shards.lengths("train") == dm.train_set.lengths()
    for split, source in (("train", dm.train_set), ("val", dm.val_set)):
        loader = shards.train_dataloader() if split == "train" else shards.val_dataloader()
        got = trajectories(loader)
        assert sorted(got) == list(range(len(source)))  # every trajectory exactly once
        for i, (obs, act) in got.items():
            item = source[i]
            np.testing.assert_array_equal(obs, item[OBS]["state"].numpy())
            np.testing.assert_array_equal(act, item[ACTION].numpy())
    # rollouts rebuild the source's environment from index.json
    env = shards.env_factory()()
    assert env.unwrapped.task == "cue"


def test_urls_and_pipe_templates_read_the_same_shards(workdir):
    _, out = exported(workdir)
    plain = ShardDataModule(str(out), batch_size=4)
    for dm in (ShardDataModule(f"file://{out}", batch_size=4),
               ShardDataModule("unused", url_template=f"pipe:cat {out}/{{name}}", batch_size=4)):  # as for s3/gcs CLIs
        dm.setup("fit")
        assert dm.obs_spec == plain.obs_spec
        assert sorted(trajectories(dm.train_dataloader())) == list(range(24))


def test_epochs_reshuffle_and_length_matches(workdir):
    _, out = exported(workdir)
    shards = ShardDataModule(str(out), batch_size=4)
    loader = shards.train_dataloader()
    orders = []
    for epoch in range(2):
        loader.sampler.set_epoch(epoch)  # what Lightning calls each epoch
        batches = [b[INDEX].tolist() for b in loader]
        assert len(batches) == len(loader)
        orders.append(batches)
    assert orders[0] != orders[1] and sorted(sum(orders[0], [])) == sorted(sum(orders[1], []))


@pytest.mark.parametrize("num_workers", [0, 2])
def test_ranks_and_workers_read_disjoint_shards_with_equal_steps(workdir, num_workers):
    _, out = exported(workdir, shard_size=3)  # 8 training shards of 3
    index = json.loads((out / "index.json").read_text())
    shards = index["splits"]["train"]
    urls, counts = [str(out / s["name"]) for s in shards], [s["count"] for s in shards]
    seen, steps = [], []
    for rank in range(2):
        stream = ShardStream(urls, counts, batch_size=2, shuffle=True, rank=rank, world=2, num_workers=num_workers, equalize=True)
        stream.epoch = 3
        loader = DataLoader(stream, batch_size=None, num_workers=num_workers)
        ids = [i for b in loader for i in b[INDEX].tolist()]
        seen.append(set(ids))
        assert len(ids) == len(set(ids))
        steps.append(len(ids) // 2)
        assert steps[-1] == len(stream)
    assert not seen[0] & seen[1]
    assert steps[0] == steps[1] > 0  # DDP: every rank the same number of steps
    with pytest.raises(ValueError, match="every reader needs a shard"):
        ShardStream(urls[:3], counts[:3], batch_size=2, shuffle=True, rank=0, world=2, num_workers=2, equalize=True)


def test_assign_shards_balances_counts():
    plan = assign_shards([10, 10, 10, 10, 3], 2, torch.Generator().manual_seed(0))
    loads = sorted(sum([10, 10, 10, 10, 3][i] for i in p) for p in plan)
    assert loads == [20, 23] and sorted(sum(plan, [])) == [0, 1, 2, 3, 4]


def test_bad_input_is_named_and_nothing_is_overwritten(workdir):
    dm, out = exported(workdir)
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(FileExistsError, match="shards"):
        export_shards(dm, out, 4)
    assert sorted(p.name for p in out.iterdir()) == before
    with pytest.raises(FileNotFoundError, match="nowhere/index.json"):
        ShardDataModule(str(workdir / "nowhere")).obs_spec
    (workdir / "bad").mkdir()
    (workdir / "bad" / "index.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad/index.json"):
        ShardDataModule(str(workdir / "bad")).obs_spec
    with pytest.raises(ValueError, match="url_template"):
        ShardDataModule(str(out), url_template="https://host/shards/x.tar")


def split_data_args(args: list[str]) -> tuple[list[str], list[str]]:
    """(the arguments without the ``--data.init_args.*`` pairs, those pairs)."""
    rest, data = [], []
    it = iter(args)
    for a in it:
        (data.extend([a, next(it)]) if a.startswith("--data.init_args.") else rest.append(a))
    return rest, data


def shard_fit_args(args: list[str], path: str, batch_size: int) -> list[str]:
    """``args`` (a memory.yaml fit) retargeted at shards through conf/memory_shards.yaml."""
    rest, _ = split_data_args(args)
    return [*rest, "--config", str(REPO / "conf" / "memory_shards.yaml"), "--data.init_args.path", path,
            "--data.init_args.batch_size", str(batch_size)]


def test_export_verb_and_training_on_shards_matches_the_source(workdir, capsys):
    args = tiny_fit_args(epochs=6, extra=["--data.init_args.num_episodes", "24", "--data.init_args.val_fraction", "0.25",
                                          "--model.lr", "0.003", "--model.warmup_steps", "1", "--trainer.callbacks.every_n_epochs", "0",
                                          "--trainer.callbacks.episodes", "2"])
    _, data = split_data_args(args)
    main(["export-shards", "--config", str(REPO / "conf" / "memory.yaml"), "--out", "shards", "--shard-size", "3", *data])
    assert "train: 18 trajectories in 6 shards" in capsys.readouterr().out

    source = cli_main(args)
    streamed = cli_main([*shard_fit_args(args, "shards", 4), "--checkpoint.root_dir", "ck_shards"])
    client = mlflow_client()
    curves = [[m.value for m in client.get_metric_history(c.trainer.logger.run_id, "train/loss_epoch")] for c in (source, streamed)]
    assert all(len(c) == 6 and c[-1] < 0.9 * c[0] for c in curves), curves
    assert all(abs(a - b) < 0.1 * a for a, b in zip(*curves)), curves  # the same learning curve up to shuffling


@pytest.mark.slow
@pytest.mark.parametrize("data", ["episodes", "shards"])
def test_ddp_two_processes_on_cpu(workdir, data):
    """A 2-process gloo DDP fit: disjoint trajectories per rank, one MLflow run, rank-0 checkpoints."""
    args = tiny_fit_args(epochs=2, extra=["--data.init_args.num_episodes", "20", "--data.init_args.val_fraction", "0.2"])
    if data == "shards":
        _, data_args = split_data_args(args)
        main(["export-shards", "--config", str(REPO / "conf" / "memory.yaml"), "--out", "shards", "--shard-size", "2", *data_args])
        args = shard_fit_args(args, "shards", 2)
    cmd = [sys.executable, "-m", "mtil", *args, "--trainer.strategy", "ddp", "--trainer.devices", "2",
           "--trainer.accelerator", "cpu", "--trainer.callbacks.every_n_epochs", "0", "--trainer.callbacks.episodes", "2",
           "--trainer.callbacks+=callbacks.data_audit.TrajectoryAudit"]
    proc = subprocess.run(cmd, cwd=workdir, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    client = mlflow_client()
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    run = runs[0]
    assert run.data.metrics["data/duplicates"] == 0 and "val/loss" in run.data.metrics and "rollout/success_rate" in run.data.metrics
    for epoch in range(2):
        path = client.download_artifacts(run.info.run_id, f"data_audit/epoch_{epoch:03d}.json", str(workdir))
        ranks = json.loads(Path(path).read_text())["ranks"]
        assert len(ranks) == 2 and len(ranks[0]) == len(ranks[1]) > 0
        assert not set(ranks[0]) & set(ranks[1])
    ckpt_dirs = list((workdir / "checkpoints" / "memory_cue").iterdir())
    assert [d.name for d in ckpt_dirs] == [run.info.run_id] and (ckpt_dirs[0] / "last.ckpt").is_file()


def test_npy_bytes_become_tensors_without_changing_them():
    import io

    from datamodules.shards import npy_tensor

    for a in (np.arange(12, dtype=np.float32).reshape(3, 4), np.full((2, 3, 5, 5), 7, np.uint8),
              np.asfortranarray(np.arange(6.0).reshape(2, 3))):
        buf = io.BytesIO()
        np.save(buf, a)
        t = npy_tensor(buf.getvalue())
        assert t.shape == a.shape and t.numpy().dtype == a.dtype and np.array_equal(t.numpy(), a)
