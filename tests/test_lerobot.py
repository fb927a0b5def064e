"""LeRobot datasets: export (v3.0 and v2.1) and read back the same trajectories, v3.0's shared files with
per-episode ranges, the error cases, tasks, statistics, and a fit from the CLI with rollouts from meta/mtil.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, mlflow_client
from datamodules.episodes import EpisodeDataModule, write_episode
from datamodules.lerobot import LeRobotDataModule, export_lerobot, read_parquet
from datamodules.memory import MemoryDataModule
from datamodules.multitask import MultiTaskDataModule
from mtil.batch import ACTION, OBS

MEMORY = dict(task="cue", delay=4, num_episodes=12, val_fraction=0.25, batch_size=4)


def memory_dm(workdir: Path, **kw) -> MemoryDataModule:
    return MemoryDataModule(data_dir=str(workdir / "episodes"), **{**MEMORY, **kw})


def camera_episodes(workdir: Path, n: int = 5, h: int = 48, w: int = 64, name: str = "cams") -> EpisodeDataModule:
    """Episodes with a smooth moving pattern as the camera (codec-friendly, as rendered scenes are) whose blue
    level is 6 x the step (so a frame's step can be read back), and two vectors; lengths 30..(30 + 3 n)."""
    rng = np.random.default_rng(0)
    d = workdir / name
    d.mkdir()
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(n):
        t = 30 + 3 * i
        frames = np.stack([np.stack([xx * 2 + 20 * i, yy * 3 + s, np.full_like(xx, 6 * s)], -1)
                           for s in range(t)]).astype(np.uint8)
        write_episode(d / f"episode_{i}.hdf5", rng.normal(size=(t, 3)), {"qpos": rng.normal(size=(t, 4)),
                      "env_state": rng.normal(size=(t, 2))}, {"top": frames})
    return EpisodeDataModule(str(d), lowdim_keys=["qpos", "env_state"], cameras=["top"], val_fraction=0.2, batch_size=2)


def same_trajectories(a, b, frame_tol: float | None = None) -> float:
    """Asserts equal actions and vectors; returns the largest mean absolute frame difference (0..255)."""
    assert len(a) == len(b)
    worst = 0.0
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert torch.equal(torch.as_tensor(x[ACTION]), y[ACTION]), i
        assert set(x[OBS]) == set(y[OBS])
        for k, u in x[OBS].items():
            u, v = torch.as_tensor(u), y[OBS][k]
            assert u.shape == v.shape and u.dtype == v.dtype, (k, u.shape, v.shape)
            if u.dtype == torch.uint8:
                worst = max(worst, (u.float() - v.float()).abs().mean().item())
            else:
                assert torch.equal(u, v), (i, k)
    if frame_tol is not None:
        assert worst <= frame_tol, worst
    return worst


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_memory_round_trip_is_exact_with_its_split_stats_and_environment(workdir, version):
    dm = memory_dm(workdir)
    info = export_lerobot(dm, workdir / "lr", version=version, source={"class_path": "datamodules.memory.MemoryDataModule",
                                                                       "init_args": {"data_dir": str(workdir / "episodes"), **MEMORY}})
    assert info["codebase_version"] == version and info["fps"] == 20 and info["splits"] == {"train": "0:9", "val": "9:12"}
    assert info["features"]["observation.state"]["shape"] == [12] and info["features"]["action"]["shape"] == [2]
    back = LeRobotDataModule(str(workdir / "lr"), batch_size=4)
    back.setup("fit")
    assert back.obs_spec == dm.obs_spec and back.action_dim == dm.action_dim
    same_trajectories(dm.train_set, back.train_set)
    same_trajectories(dm.val_set, back.val_set)
    for k in dm.stats:  # the training split's, recomputed: the same numbers
        assert torch.allclose(back.stats[k]["mean"], dm.stats[k]["mean"]) and torch.allclose(back.stats[k]["std"], dm.stats[k]["std"])
    env = back.env_factory()()
    obs, _ = env.reset(seed=3)
    assert obs.shape == (12,)
    # the dataset's own statistics cover every episode (train and validation), as LeRobot computes them
    own = LeRobotDataModule(str(workdir / "lr"), stats="dataset")
    own.setup("fit")
    every = np.concatenate([dm.train_set.lowdim_arrays(i)["state"] for i in range(len(dm.train_set))]
                           + [dm.val_set.lowdim_arrays(i)["state"] for i in range(len(dm.val_set))])
    assert np.allclose(own.stats["state"]["mean"].numpy(), every.mean(0), atol=1e-5)
    assert np.allclose(own.stats["state"]["std"].numpy(), every.std(0), atol=1e-5)


def test_v3_packs_episodes_into_shared_files_with_per_episode_ranges(workdir):
    dm = camera_episodes(workdir, n=5)
    export_lerobot(dm, workdir / "one", fps=25)  # everything in one file of each: how large an episode is
    per_episode = sum(p.stat().st_size for p in (workdir / "one" / "videos").rglob("*.mp4")) / 5 / 1e6
    export_lerobot(dm, workdir / "lr", fps=25, data_file_mb=0.004, video_file_mb=1.5 * per_episode)
    meta = read_parquet(workdir / "lr" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [m["episode_index"] for m in meta] == list(range(5))
    files = [(m["videos/observation.images.top/file_index"], m["videos/observation.images.top/from_timestamp"]) for m in meta]
    shared = [(a, b) for a, b in zip(files, files[1:]) if a[0] == b[0]]
    assert shared and all(b[1] > 0 for _, b in shared), files  # an episode starting inside a file, after another
    assert len({f for f, _ in files}) > 1  # and more than one video file
    data_files = {m["data/file_index"] for m in meta}
    assert 1 < len(data_files) < 5  # several episodes per parquet file, more than one file
    for m in meta:
        assert m["videos/observation.images.top/to_timestamp"] - m["videos/observation.images.top/from_timestamp"] == \
            pytest.approx(m["length"] / 25)
    back = LeRobotDataModule(str(workdir / "lr"))
    back.setup("fit")
    assert back.obs_spec == dm.obs_spec
    dm.setup("fit")
    err = max(same_trajectories(dm.train_set, back.train_set), same_trajectories(dm.val_set, back.val_set))
    assert err < 2.0, err  # AV1 at crf 30 on this pattern: about 1 grey level on average
    for ds in (back.train_set, back.val_set):  # every frame is its own step's frame (blue = 6 x step, read back within half a step)
        for i in range(len(ds)):
            blue = ds[i][OBS]["top"][:, 2].float().mean((1, 2))
            assert (blue - 6 * torch.arange(len(blue))).abs().max() < 3.0, (i, blue)


def test_v21_one_file_per_episode_h264(workdir):
    dm = camera_episodes(workdir, n=3)
    info = export_lerobot(dm, workdir / "lr", version="v2.1", fps=25, vcodec="h264")
    assert info["video_path"] == "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    assert sorted(p.name for p in (workdir / "lr" / "videos" / "chunk-000" / "observation.images.top").iterdir()) == \
        [f"episode_{i:06d}.mp4" for i in range(3)]
    lines = (workdir / "lr" / "meta" / "episodes_stats.jsonl").read_text().splitlines()
    assert len(lines) == 3 and "observation.state" in json.loads(lines[0])["stats"]
    back = LeRobotDataModule(str(workdir / "lr"), image_size=[24, 32])
    back.setup("fit")
    assert back.obs_spec["top"] == [3, 24, 32] and back.train_set[0][OBS]["top"].shape[1:] == (3, 24, 32)
    dm.setup("fit")
    assert torch.equal(back.train_set[1][ACTION], dm.train_set[1][ACTION])


def test_frame_cache_serves_the_decoded_frames(workdir):
    dm = camera_episodes(workdir, n=3)
    export_lerobot(dm, workdir / "lr", fps=25)
    back = LeRobotDataModule(str(workdir / "lr"), frame_cache=str(workdir / "cache"))
    back.setup("fit")
    first = back.train_set[0][OBS]["top"]
    cached = list((workdir / "cache" / "top").glob("*.npy"))
    assert len(cached) == 1
    (workdir / "lr" / "videos").rename(workdir / "videos_gone")  # decoding is impossible now; the cache answers
    assert torch.equal(back.train_set[0][OBS]["top"], first)


def test_tasks_become_a_task_code(workdir):
    tasks = [{"class_path": "datamodules.memory.MemoryDataModule",
              "init_args": {"data_dir": str(workdir / f"t{k}"), "task": "cue", "delay": 3 + k, "num_episodes": 6, "val_fraction": 0.34}}
             for k in range(2)]
    dm = MultiTaskDataModule(tasks, names=["reach the cued target", "reach it later"], batch_size=2)
    export_lerobot(dm, workdir / "lr", fps=20)
    back = LeRobotDataModule(str(workdir / "lr"))
    assert back.distinct_tasks == ["reach it later", "reach the cued target"]
    assert back.obs_spec["task"] == [2]
    back.setup("fit")
    codes = {tuple(back.train_set[i][OBS]["task"][0].tolist()) for i in range(len(back.train_set))}
    assert codes == {(1.0, 0.0), (0.0, 1.0)}
    back.select_task(0)
    back.setup("fit")
    assert {tuple(back.train_set[i][OBS]["task"][0].tolist()) for i in range(len(back.train_set))} == {(1.0, 0.0)}
    none = LeRobotDataModule(str(workdir / "lr"), task_embedding="none")
    assert "task" not in none.obs_spec
    # rollouts of task k: the source's environment of the task with that name, with this dataset's code
    for k, delay in ((0, 4), (1, 3)):  # "reach it later" is the source's task 1 (delay 4)
        env = back.env_factory(task=k)()
        obs, _ = env.reset(seed=0)
        assert env.unwrapped.delay == delay and obs["task"].tolist() == back.codes[k].tolist()


def test_window_reads_decode_only_their_frames_and_match_the_episode(workdir):
    dm = camera_episodes(workdir, n=3)
    export_lerobot(dm, workdir / "lr", fps=25)
    for cache in (None, str(workdir / "cache")):
        back = LeRobotDataModule(str(workdir / "lr"), frame_cache=cache)
        back.setup("fit")
        ds = back.train_set
        steps = np.array([7, 8, 9, 9, 10, 11])  # a window's observation steps (repeats at the start are padding)
        whole = ds[1]
        part = ds.read_steps(1, steps)
        for k, v in whole[OBS].items():
            assert torch.equal(part[OBS][k], v[torch.from_numpy(steps)]), (cache, k)
        assert torch.equal(part[ACTION], whole[ACTION])
    other = workdir / "lr_b"
    export_lerobot(camera_episodes(workdir, n=3, name="cams_b"), other, fps=25)
    b = LeRobotDataModule(str(other), frame_cache=str(workdir / "cache"))  # one cache folder, two datasets
    b.setup("fit")
    assert len(list((workdir / "cache" / "top").glob("*.npy"))) == 1
    b.train_set[1]
    assert len(list((workdir / "cache" / "top").glob("*.npy"))) == 2


def test_a_dataset_from_elsewhere_gets_lerobot_names_and_no_environment(workdir):
    dm = camera_episodes(workdir, n=3)
    export_lerobot(dm, workdir / "lr", fps=25)
    (workdir / "lr" / "meta" / "mtil.json").unlink()
    back = LeRobotDataModule(str(workdir / "lr"))
    assert back.obs_spec == {"state": [4], "environment_state": [2], "top": [3, 48, 64]}
    assert back.env_factory() is None and "export-lerobot" in back.env_hint()
    only = LeRobotDataModule(str(workdir / "lr"), obs_keys=["observation.state"])
    assert only.obs_spec == {"state": [4]}
    # a dataset recorded in a simulator this project has: its features renamed to the environment's observations
    named = LeRobotDataModule(str(workdir / "lr"), rename={"observation.state": "state", "observation.images.top": "camera"},
                              env={"class_path": "datamodules.memory.MemoryDataModule", "init_args": {"delay": 4}})
    assert set(named.obs_spec) == {"state", "environment_state", "camera"}
    assert named.env_factory()().unwrapped.delay == 4
    with pytest.raises(KeyError, match="observation.nope"):
        LeRobotDataModule(str(workdir / "lr"), rename={"observation.nope": "x"})


def test_bad_datasets_are_refused_naming_the_file_and_episode(workdir):
    dm = camera_episodes(workdir, n=3)
    export_lerobot(dm, workdir / "lr", fps=25, data_file_mb=0.0005)
    root = workdir / "lr"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LeRobotDataModule(str(workdir / "nowhere"))
    with pytest.raises(KeyError, match="observation.images.side"):
        LeRobotDataModule(str(root), obs_keys=["observation.state", "observation.images.side"])
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(ValueError, match=r"info.json: codebase_version 'v1.6' is not supported"):
        LeRobotDataModule(str(root))
    (root / "meta" / "info.json").write_text(json.dumps(info))

    data = root / "data" / "chunk-000" / "file-001.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])  # truncated
    back = LeRobotDataModule(str(root), val_fraction=0.0)
    with pytest.raises(OSError, match=r"file-001.parquet: cannot be read as parquet \(episode \d\)"):
        back.setup("fit")

    root2 = workdir / "lr2"
    export_lerobot(camera_episodes(workdir, n=2, name="cams2"), root2, fps=25)
    video = root2 / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4"
    video.write_bytes(b"\x00" * 4096)
    back = LeRobotDataModule(str(root2))
    back.setup("fit")
    with pytest.raises(OSError, match=r"file-000.mp4: cannot decode the video \(episode \d, observation.images.top\)"):
        back.train_set[0]


def test_nan_in_a_lerobot_dataset_names_the_episode(workdir):
    dm = memory_dm(workdir)
    export_lerobot(dm, workdir / "lr")
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = workdir / "lr" / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    action = np.asarray(table.column("action").combine_chunks().flatten()).reshape(table.num_rows, -1).copy()
    action[40, 1] = np.nan
    fixed = pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), 2)
    pq.write_table(table.set_column(table.column_names.index("action"), "action", fixed), path)
    with pytest.raises(ValueError, match=r"file-000.parquet: episode \d+: 'action' holds 1 non-finite"):
        LeRobotDataModule(str(workdir / "lr")).setup("fit")


@pytest.mark.slow
def test_export_then_fit_from_the_cli_with_rollouts(workdir):
    from mtil.cli import main

    small = ["--data.init_args.data_dir", "data/cue", "--data.init_args.num_episodes", "12", "--data.init_args.delay", "4"]
    main(["export-lerobot", "--config", str(REPO / "conf" / "memory.yaml"), *small, "--out", "data/lerobot/memory_cue"])
    assert (workdir / "data" / "lerobot" / "memory_cue" / "meta" / "mtil.json").is_file()
    main(["fit", "--config", str(REPO / "conf" / "memory_lerobot.yaml"), "--trainer.max_epochs", "2",
          "--trainer.enable_progress_bar", "false", "--trainer.callbacks.every_n_epochs", "2",
          "--trainer.callbacks.episodes", "4", "--data.init_args.batch_size", "4",
          "--model.backbone.d_model", "16", "--model.backbone.d_state", "8", "--model.backbone.headdim", "8",
          "--model.encoder.lowdim_hidden", "16"])
    client = mlflow_client()
    run = client.search_runs([client.get_experiment_by_name("memory_cue_lerobot").experiment_id])[0]
    assert run.info.status == "FINISHED"
    assert "rollout/success_rate" in run.data.metrics and "val/loss" in run.data.metrics
