"""Robomimic files (both controller-config generations, filter keys, low-dim and image keys), robosuite rollouts."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from mtil.batch import ACTION, OBS
from datamodules.generate import generate_robomimic
from datamodules.robomimic import RobomimicDataModule
from robomimic_files import write_robomimic

pytestmark = pytest.mark.sim

@pytest.mark.parametrize("filters", [True, False])
@pytest.mark.parametrize("images", [False, True])
def test_reads_robomimic_files(tmp_path, filters, images):
    path = tmp_path / "d.hdf5"
    write_robomimic(path, filters=filters, images=images)
    keys = ["robot0_eef_pos", "object"] + (["agentview_image"] if images else [])
    dm = RobomimicDataModule(str(path), obs_keys=keys, batch_size=2)
    assert dm.action_dim == 7 and dm.obs_spec["object"] == [10]
    dm.setup()
    assert len(dm.train_set) == 3 and len(dm.val_set) == 1
    if filters:
        assert dm.val_set.demos == ["demo_3"]
    batch = next(iter(dm.train_dataloader()))
    assert batch[ACTION].shape[-1] == 7
    if images:
        assert batch[OBS]["agentview_image"].shape[2:] == (3, 84, 84) and batch[OBS]["agentview_image"].dtype == torch.uint8


@pytest.mark.parametrize("old", [True, False])
def test_rollout_from_env_args_both_controller_generations(tmp_path, old):
    path = tmp_path / "d.hdf5"
    write_robomimic(path, old=old)
    dm = RobomimicDataModule(str(path), obs_keys=["robot0_eef_pos", "object", "agentview_image"][:2])
    env = dm.env_factory()()
    obs, _ = env.reset(seed=0)
    assert obs["object"].shape == (10,)
    for _ in range(3):
        obs, r, term, trunc, info = env.step(np.zeros(7))
    assert "success" in info
    env.close()


def test_upright_camera_observation(tmp_path):
    from mtil.envs.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv({"env_name": "Lift", "env_kwargs": {"robots": ["Panda"]}}, ["agentview_image"])
    obs, _ = env.reset(seed=0)
    img = obs["agentview_image"]
    assert img.shape == (3, 84, 84) and img.dtype == np.uint8
    raw = env.raw._get_observations()["agentview_image"]
    assert np.array_equal(img.transpose(1, 2, 0), raw[::-1])  # flipped upright
    env.close()


def test_fast_render_leaves_out_shadows_and_reflections_in_every_frame(tmp_path):
    import mujoco

    from mtil.envs.robosuite_env import RobosuiteEnv

    args = {"env_name": "Lift", "env_kwargs": {"robots": ["Panda"]}}
    full, fast = RobosuiteEnv(args, ["agentview_image"]), RobosuiteEnv({**args, "fast_render": True}, ["agentview_image"])
    off = [mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION]
    for seed in (0, 1):  # robosuite makes a new render context at each (hard) reset
        a, _ = full.reset(seed=seed)
        b, _ = fast.reset(seed=seed)
        assert [fast.sim._render_context_offscreen.scn.flags[f] for f in off] == [0, 0]
        assert [full.sim._render_context_offscreen.scn.flags[f] for f in off] == [1, 1]
        assert np.allclose(full.sim.get_state().flatten(), fast.sim.get_state().flatten())  # the same scene ...
        assert not np.array_equal(a["agentview_image"], b["agentview_image"])  # ... rendered otherwise
        # the first frame of an episode is rendered as the later ones are
        again = fast.raw._get_observations(force_update=True)["agentview_image"][::-1].transpose(2, 0, 1)
        assert np.array_equal(b["agentview_image"], again)
    full.close()
    fast.close()


def test_generation_with_fast_render_keeps_it_for_rollouts(tmp_path):
    out = tmp_path / "lift.hdf5"
    generate_robomimic("Lift", 1, out, images=True, fast_render=True)
    with h5py.File(out, "r") as f:
        assert json.loads(f["data"].attrs["env_args"])["fast_render"] is True
    dm = RobomimicDataModule(str(out), obs_keys=["robot0_eef_pos", "agentview_image"])
    env = dm.env_factory()()
    assert env.fast_render
    env.close()
    planned = RobomimicDataModule(str(tmp_path / "new.hdf5"), obs_keys=["robot0_eef_pos", "agentview_image"],
                                  generate_task="Lift", generate_fast_render=True)
    assert planned.env_args["fast_render"] is True  # what the generation will write


def test_generate_one_lift_episode(tmp_path):
    out = tmp_path / "lift.hdf5"
    stats = generate_robomimic("Lift", 1, out)
    assert stats["written"] == 1 and stats["success_rate"] == 1.0
    with h5py.File(out, "r") as f:
        args = json.loads(f["data"].attrs["env_args"])
        assert args["env_name"] == "Lift" and "controller_configs" in args["env_kwargs"]
        g = f["data/demo_0"]
        T = g.attrs["num_samples"]
        assert g["actions"].shape == (T, 7) and np.abs(g["actions"][()]).max() <= 1
        assert g["states"].shape[0] == T and g["dones"][-1] == 1 and f["data"].attrs["total"] == T
        for k in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"):
            assert g[f"obs/{k}"].shape[0] == T and g[f"next_obs/{k}"].shape[0] == T
        assert list(f["mask/train"][()]) == [b"demo_0"]
    # the recorded states replay to the same observations
    from mtil.envs.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv(args, ["object"])
    env.reset(seed=0)
    with h5py.File(out, "r") as f:
        env.sim.set_state_from_flattened(f["data/demo_0/states"][5])
        env.sim.forward()
        assert np.allclose(env.raw._get_observations(force_update=True)["object-state"][:3], f["data/demo_0/obs/object"][5][:3], atol=1e-4)


def test_bad_demos_are_refused_at_setup_naming_file_demo_and_key(tmp_path):
    """Every check runs when the data module is set up (before any training), for training and validation demos."""
    def broken(name, edit):
        path = tmp_path / name
        write_robomimic(path)
        with h5py.File(path, "a") as f:
            edit(f)
        return RobomimicDataModule(str(path), obs_keys=["robot0_eef_pos", "object"])

    def nan_action(f):
        f["data/demo_3/actions"][2, 1] = np.nan  # demo_3 is the validation demo

    def inf_obs(f):
        f["data/demo_1/obs/object"][0, 0] = np.inf

    def no_key(f):
        del f["data/demo_2/obs/object"]

    def zero_steps(f):
        g = f["data/demo_0"]
        for key in ("actions", "obs/robot0_eef_pos", "obs/object"):
            del g[key]
        g.create_dataset("actions", data=np.zeros((0, 7)))
        g.create_dataset("obs/robot0_eef_pos", data=np.zeros((0, 3)))
        g.create_dataset("obs/object", data=np.zeros((0, 10)))

    cases = [
        ("nan.hdf5", nan_action, ValueError, r"nan.hdf5:data/demo_3: 'action' holds 1 non-finite .* step 2\) in the validation data"),
        ("inf.hdf5", inf_obs, ValueError, r"inf.hdf5:data/demo_1: 'object' holds 1 non-finite .* in the training data"),
        ("nokey.hdf5", no_key, KeyError, r"nokey.hdf5: data/demo_2/obs has no key 'object'"),
        ("zero.hdf5", zero_steps, ValueError, r"zero.hdf5:data/demo_0: has 0 steps"),
    ]
    for name, edit, error, pattern in cases:
        with pytest.raises(error, match=pattern):
            broken(name, edit).setup()
    typo = tmp_path / "typo.hdf5"
    write_robomimic(typo)
    with pytest.raises(KeyError, match=r"typo.hdf5: no filter key mask/trian \(data.init_args.train_filter\); the file has \['train', 'valid'\]"):
        RobomimicDataModule(str(typo), obs_keys=["object"], train_filter="trian").setup()


def test_bad_input_names_file_and_key(tmp_path):
    path = tmp_path / "d.hdf5"
    write_robomimic(path)
    with pytest.raises(KeyError, match=r"d.hdf5: unknown observation key 'robot0_eef_poss'"):
        _ = RobomimicDataModule(str(path), obs_keys=["robot0_eef_poss"]).obs_spec
    bad = tmp_path / "noargs.hdf5"
    write_robomimic(bad, env_args=False)
    with pytest.raises(KeyError, match=r"noargs.hdf5: no data.attrs\['env_args'\]"):
        _ = RobomimicDataModule(str(bad), obs_keys=["object"]).env_args
    empty = tmp_path / "empty.hdf5"
    write_robomimic(empty, empty_filter=True)
    with pytest.raises(ValueError, match=r"empty.hdf5: filter key mask/train \(data.init_args.train_filter\) is empty"):
        RobomimicDataModule(str(empty), obs_keys=["object"]).setup()
    with pytest.raises(FileNotFoundError, match="missing.hdf5"):
        _ = RobomimicDataModule(str(tmp_path / "missing.hdf5"), obs_keys=["object"]).obs_spec


def test_square_rollouts_report_the_stage_they_reached():
    """``info["stage_success"]``: grasp, lift, over the peg, success — latched, so a failure says where it stopped."""
    from mtil.envs.robosuite_env import RobosuiteEnv
    from mtil.envs.robosuite_scripted import scripted_actions

    env = RobosuiteEnv({"env_name": "NutAssemblySquare", "env_kwargs": {"robots": ["Panda"]}}, ["object"])
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(np.zeros(7))
    assert info["stage_success"] == [False, False, False, False]
    env.reset(seed=0)  # the scripted policy succeeds on this seed
    acts, seen = scripted_actions(env.raw), []
    for _ in range(env.horizon):
        _, _, term, trunc, info = env.step(next(acts))
        seen.append(info["stage_success"])
        if term or trunc:
            break
    assert seen[-1] == [True, True, True, True]
    first = [next(i for i, s in enumerate(seen) if s[j]) for j in range(4)]
    assert first == sorted(first) and len(set(first)) == 4  # reached one after another
    assert all(a <= b for prev, now in zip(seen, seen[1:]) for a, b in zip(prev, now))  # never un-reached
    env.close()


def test_noisy_collection_executes_perturbed_actions_and_records_the_scripted_label(tmp_path):
    """DART-style generation: the labels are the scripted policy's, the executed actions differ on the steered
    dimensions only (and not after the last stage before success), and the states recorded are the perturbed
    trajectory's."""
    clean, noisy = tmp_path / "clean.hdf5", tmp_path / "noisy.hdf5"
    generate_robomimic("Lift", 1, clean)
    stats = generate_robomimic("Lift", 1, noisy, action_noise=0.2)
    assert stats["written"] == 1
    with h5py.File(noisy, "r") as f, h5py.File(clean, "r") as c:
        assert f["data"].attrs["action_noise"] == 0.2 and "executed_actions" not in c["data/demo_0"]
        label, run = f["data/demo_0/actions"][()], f["data/demo_0/executed_actions"][()]
        diff = np.abs(label - run).max(axis=0)
        assert (diff[[0, 1, 2, 5]] > 0.05).all() and (diff[[3, 4, 6]] == 0).all()
        assert np.abs(run).max() <= 1
        assert np.array_equal(label[-10:], run[-10:])  # clean finish: no noise once the cube is grasped
        assert f["data"].attrs["action_noise_clean_finish"]
        n = min(len(label), c["data/demo_0/actions"].shape[0])
        assert not np.allclose(f["data/demo_0/obs/robot0_eef_pos"][:n], c["data/demo_0/obs/robot0_eef_pos"][:n])
    with pytest.raises(ValueError, match="action_noise"):
        generate_robomimic("Lift", 1, tmp_path / "bad.hdf5", action_noise=-1)


def test_square_expert_benchmark_at_its_defaults_is_the_scripted_expert():
    """benchmarks/square_expert.py with no change runs the same episode as ``scripted_actions`` (same end, same
    step), and measures the nut's tilt in the grasp."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from square_expert import attempt

    from mtil.envs.robosuite_env import RobosuiteEnv
    from mtil.envs.robosuite_scripted import scripted_actions

    env = RobosuiteEnv({"env_name": "NutAssemblySquare", "env_kwargs": {"robots": ["Panda"]}}, ["object"])
    env.reset(seed=3)
    acts = scripted_actions(env.raw)
    for steps in range(1, env.horizon + 1):
        _, _, term, trunc, info = env.step(next(acts))
        if term or trunc:
            break
    row = attempt(env, 3, carry_gain=12.0, level=0.0, closed_loop=False)
    env.close()
    assert row["success"] == info["success"] and row["steps"] == steps
    assert 0.0 <= row["tilt_lift"] < 90.0 and 0.0 <= row["tilt_release"] < 90.0


def test_an_interrupted_generation_continues_to_the_same_file(tmp_path, monkeypatch, capsys):
    import mtil.envs.robosuite_scripted as scripted

    whole = tmp_path / "whole.hdf5"
    generate_robomimic("Lift", 2, whole)
    real, calls = scripted.scripted_actions, []

    def stop_on_second_attempt(raw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(raw)

    out = tmp_path / "lift.hdf5"
    monkeypatch.setattr(scripted, "scripted_actions", stop_on_second_attempt)
    with pytest.raises(KeyboardInterrupt):
        generate_robomimic("Lift", 2, out)
    partial = tmp_path / ".lift.hdf5.partial"
    assert not out.exists() and partial.exists()
    assert "stopped after 1 of 2 demonstrations" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"\.lift\.hdf5\.partial: an interrupted generation with other settings"):
        generate_robomimic("Lift", 2, out, seed=7)
    monkeypatch.setattr(scripted, "scripted_actions", real)
    stats = generate_robomimic("Lift", 2, out)
    assert "continuing after 1 demonstrations" in capsys.readouterr().out
    assert stats["written"] == 2 and out.exists() and not partial.exists()
    with h5py.File(out, "r") as f, h5py.File(whole, "r") as g:
        assert sorted(f["data"]) == sorted(g["data"]) == ["demo_0", "demo_1"]
        for name in ("demo_0", "demo_1"):
            np.testing.assert_array_equal(f[f"data/{name}/actions"][()], g[f"data/{name}/actions"][()])
            np.testing.assert_array_equal(f[f"data/{name}/obs/object"][()], g[f"data/{name}/obs/object"][()])
        assert f["data"].attrs["total"] == g["data"].attrs["total"]
        assert list(f["mask/train"][()]) == list(g["mask/train"][()]) and "progress" not in f.attrs
    # a partial left unreadable (killed while writing) is moved aside and the generation starts over
    partial.write_bytes(b"not an hdf5 file")
    assert generate_robomimic("Lift", 1, tmp_path / "lift.hdf5")["written"] == 1
    assert (tmp_path / ".lift.hdf5.partial.corrupt").exists()


def test_generation_in_worker_processes_writes_the_same_file(tmp_path, monkeypatch):
    """Two workers, replaced by fresh processes after every attempt (two rounds), stopped early in the second:
    demonstration for demonstration, frames included, the file of a generation in this process."""
    import concurrent.futures
    import multiprocessing

    import datamodules.generate as gen

    one, two = tmp_path / "one.hdf5", tmp_path / "two.hdf5"
    gen.generate_robomimic("Lift", 3, one, images=True, fast_render=True)
    pools = []

    class CountedPool(concurrent.futures.ProcessPoolExecutor):
        def __init__(self, *args, **kwargs):
            pools.append(args[0])
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", CountedPool)
    monkeypatch.setattr(gen, "ATTEMPTS_PER_WORKER", 1)
    stats = gen.generate_robomimic("Lift", 3, two, images=True, fast_render=True, workers=2)
    assert stats["written"] == 3 and stats["attempts"] == 3 and not multiprocessing.active_children()
    assert pools == [2, 2]  # two rounds of two fresh worker processes: seeds 0-1, then 2-3 (stopped after seed 2)
    with h5py.File(one, "r") as f, h5py.File(two, "r") as g:
        assert sorted(f["data"]) == sorted(g["data"]) == ["demo_0", "demo_1", "demo_2"]
        for name in f["data"]:
            for key in ("actions", "states", "rewards", "obs/agentview_image", "next_obs/robot0_eye_in_hand_image",
                        "obs/object"):
                np.testing.assert_array_equal(f[f"data/{name}/{key}"][()], g[f"data/{name}/{key}"][()], err_msg=f"{name}/{key}")
        assert f["data"].attrs["env_args"] == g["data"].attrs["env_args"]
        assert list(f["mask/train"][()]) == list(g["mask/train"][()])
    with pytest.raises(ValueError, match="workers must be >= 1"):
        gen.generate_robomimic("Lift", 1, tmp_path / "bad.hdf5", workers=0)
