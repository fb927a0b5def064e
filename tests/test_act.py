"""ACT / ALOHA: scripted generation in ACT's layout, reading ACT's files, headless rollouts, bad input."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
import torch

from datamodules.act import ACTDataModule
from datamodules.generate import generate_act_episodes
from datamodules.episodes import EpisodeDataModule
from mtil.batch import ACTION, OBS

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("act")
    stats = generate_act_episodes("sim_transfer_cube", 1, out, cameras=("top",), height=48, width=64)
    return out, stats


def test_generation_writes_acts_layout(generated):
    out, stats = generated
    assert stats["written"] == 1 and stats["success_rate"] == 1.0
    with h5py.File(out / "episode_0.hdf5", "r") as f:
        assert bool(f.attrs["sim"]) is True
        assert f["action"].shape == (400, 14) and f["action"].dtype == np.float32
        assert f["observations/qpos"].shape == (400, 14) and f["observations/qvel"].shape == (400, 14)
        assert f["observations/images/top"].shape == (400, 48, 64, 3) and f["observations/images/top"].dtype == np.uint8
        assert f["observations/env_state"].shape == (400, 7)
        assert f["observations/images/top"][()].std() > 5  # a real rendered scene, not a blank buffer
    # a re-run continues after the episodes already there: none is missing
    assert generate_act_episodes("sim_transfer_cube", 1, out, ("top",), 48, 64)["written"] == 0


def test_frames_are_compressed_by_default_and_read_as_acts_loader_reads_them(tmp_path, capsys):
    # the same episode written twice, with the default compression and without (fast_render: a quarter of the
    # rendering time, and compression does not depend on how the frames were lit)
    gz_dir, plain = tmp_path / "gzip", tmp_path / "plain"
    generate_act_episodes("sim_transfer_cube", 1, gz_dir, ("top",), 48, 64, fast_render=True)
    generate_act_episodes("sim_transfer_cube", 1, plain, ("top",), 48, 64, compression=None, fast_render=True)
    said = capsys.readouterr().out
    assert "1 episodes x 400 steps x 1 camera(s) at 48x64: 4 MB of frames uncompressed, written gzip" in said
    assert "1 episodes x 400 steps x 1 camera(s) at 48x64: 4 MB of frames uncompressed, written uncompressed" in said
    with h5py.File(gz_dir / "episode_0.hdf5", "r") as f, h5py.File(plain / "episode_0.hdf5", "r") as g:
        zipped, raw = f["/observations/images/top"], g["/observations/images/top"]
        assert zipped.compression == "gzip" and raw.compression is None
        # ACT's EpisodicDataset reads one frame as root[f'/observations/images/{cam}'][start_ts]
        for t in (0, 137, 399):
            np.testing.assert_array_equal(zipped[t], raw[t])
        np.testing.assert_array_equal(f["action"][()], g["action"][()])
        assert f["/observations/images/top"][()].std() > 5  # a rendered scene, not a blank buffer
    assert (gz_dir / "episode_0.hdf5").stat().st_size < 0.7 * (plain / "episode_0.hdf5").stat().st_size


# ACT's scripted_policy.py (PickAndTransferPolicy, InsertionPolicy), read as constants: the waypoint times and
# the offsets from the meet point / object, which the generator must reproduce exactly.
ACT_TRANSFER_LEFT = [(0, None, 0), (100, [-0.1, 0, -0.02], 1), (260, [0.02, 0, -0.02], 1), (310, [0.02, 0, -0.02], 0),
                     (360, [-0.1, 0, -0.02], 0), (400, [-0.1, 0, -0.02], 0)]
ACT_TRANSFER_RIGHT_T = [0, 90, 130, 170, 200, 220, 310, 360, 400]
ACT_MEET_TRANSFER = np.array([0.0, 0.5, 0.25])


def test_scripted_waypoints_and_interpolation_are_acts():
    from mtil.envs.aloha_scripted import interpolate, scripted_waypoints

    left0 = np.array([-0.3, 0.5, 0.3, 1, 0, 0, 0.0])
    right0 = np.array([0.3, 0.5, 0.3, 0.7071068, 0, 0, 0.7071068])
    left, right = scripted_waypoints("sim_transfer_cube", np.array([0.1, 0.5, 0.05, 1, 0, 0, 0]), left0, right0)
    assert [w.t for w in left] == [t for t, _, _ in ACT_TRANSFER_LEFT] and [w.t for w in right] == ACT_TRANSFER_RIGHT_T
    for w, (t, offset, grip) in zip(left, ACT_TRANSFER_LEFT):
        assert w.gripper == grip
        if offset is not None:
            np.testing.assert_allclose(w.xyz, ACT_MEET_TRANSFER + offset)
    np.testing.assert_allclose(left[4].quat, [1, 0, 0, 0])  # ACT turns the left gripper upright at t = 360
    np.testing.assert_allclose(left[1].quat, [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])  # 90° about x
    # ACT's arithmetic (scripted_policy.BasePolicy.interpolate): t_frac = (t - t0) / (t1 - t0), quaternions
    # not renormalised; its targets are exactly these (benchmarks/act_reference.py compares with ACT's run)
    frac = 50 / 100
    expect = np.concatenate([left0[:3] + (left[1].xyz - left0[:3]) * frac, left0[3:] + (left[1].quat - left0[3:]) * frac, [frac]])
    np.testing.assert_array_equal(interpolate(left, 50), expect)
    # insertion: both pick orientations start from the right gripper's initial orientation, as in ACT
    l_ins, r_ins = scripted_waypoints("sim_insertion", np.zeros(14) + 0.1, left0, right0)
    half = np.deg2rad(30)
    rot = lambda a: np.array([np.cos(a), 0, np.sin(a), 0])  # noqa: E731 - about y
    mul = lambda p, q: np.array([p[0] * q[0] - p[1:] @ q[1:], *(p[0] * q[1:] + q[0] * p[1:] + np.cross(p[1:], q[1:]))])  # noqa: E731
    np.testing.assert_allclose(l_ins[1].quat, mul(right0[3:], rot(half)), atol=1e-12)
    np.testing.assert_allclose(r_ins[1].quat, mul(right0[3:], rot(-half)), atol=1e-12)
    assert [w.t for w in l_ins] == [0, 120, 170, 220, 285, 340, 400]


def test_recorded_episode_follows_acts_recording(generated):
    """action[0] is the start pose (ACT records the reset's joint positions as the first target), image datasets
    hold one chunk per frame, and frames are rendered with ACT's shadows unless fast_render."""
    out, _ = generated
    with h5py.File(out / "episode_0.hdf5", "r") as f:
        action, qpos = f["action"][()], f["observations/qpos"][()]
        assert f["observations/images/top"].chunks == (1, 48, 64, 3)
    np.testing.assert_array_equal(action[0, :6], qpos[0, :6])  # the left arm's start pose, not one step later
    np.testing.assert_array_equal(action[0, 7:13], qpos[0, 7:13])
    from mtil.envs.aloha import AlohaEnv

    assert AlohaEnv("sim_transfer_cube").physics.model.vis.quality.shadowsize > 0
    assert AlohaEnv("sim_transfer_cube", fast_render=True).physics.model.vis.quality.shadowsize == 0


def test_lowdim_mode_on_acts_own_files_says_which_mode_they_support(tmp_path):
    write_act_file(tmp_path / "episode_0.hdf5")
    with pytest.raises(ValueError, match=r"no /observations/env_state .* they support obs_mode: images \(cameras \['top'\]\)"):
        _ = ACTDataModule(str(tmp_path), obs_mode="lowdim", generate=False, num_episodes=1).obs_spec


def write_act_file(path, T=30, action_dim=14, cams=("top",)):
    """An episode as ACT's own record_sim_episodes.py writes it (float64 arrays, HWC uint8 images)."""
    with h5py.File(path, "w") as root:
        root.attrs["sim"] = True
        obs = root.create_group("observations")
        img = obs.create_group("images")
        for c in cams:
            img.create_dataset(c, data=np.random.randint(0, 255, (T, 24, 32, 3), dtype=np.uint8), chunks=(1, 24, 32, 3))
        obs.create_dataset("qpos", data=np.random.randn(T, 14))
        obs.create_dataset("qvel", data=np.random.randn(T, 14))
        root.create_dataset("action", data=np.random.randn(T, action_dim))


def test_data_module_reads_acts_own_files(tmp_path):
    for i in range(3):
        write_act_file(tmp_path / f"episode_{i}.hdf5", T=20 + i)
    dm = ACTDataModule(str(tmp_path), obs_mode="images", cameras=["top"], image_size=(12, 16), generate=False,
                       num_episodes=3, batch_size=2, augment=True)
    assert dm.obs_spec == {"qpos": [14], "top": [3, 12, 16]} and dm.action_dim == 14
    dm.prepare_data()
    dm.setup()
    batch = next(iter(dm.train_dataloader()))
    assert batch[OBS]["top"].shape[2:] == (3, 12, 16) and batch[OBS]["top"].dtype == torch.uint8
    assert batch[ACTION].shape[-1] == 14 and dm.stats["qpos"]["mean"].shape == (14,)


def test_headless_rollout_of_a_few_steps():
    from mtil.envs.aloha import AlohaEnv

    env = AlohaEnv("sim_insertion", cameras=("top",), height=48, width=64)
    obs, info = env.reset(seed=3)
    assert obs["top"].shape == (3, 48, 64) and obs["env_state"].shape == (14,)
    for _ in range(3):
        obs, r, term, trunc, info = env.step(obs["qpos"])
    assert set(info) >= {"success", "final_success", "stage_success"} and not info["success"]
    assert env.render().shape == (240, 320, 3)
    env.close()


def test_bad_input_names_file_and_key(tmp_path):
    write_act_file(tmp_path / "episode_0.hdf5")
    with pytest.raises(KeyError, match=r"camera 'wrist' not in the episodes \(has: \['top'\]\)"):
        _ = ACTDataModule(str(tmp_path), cameras=["wrist"], generate=False).obs_spec
    other = tmp_path / "other"
    other.mkdir()
    write_act_file(other / "episode_0.hdf5")
    write_act_file(other / "episode_1.hdf5", action_dim=16)
    dm = EpisodeDataModule(str(other), lowdim_keys=["qpos"], val_fraction=0)
    with pytest.raises(ValueError, match=r"episode_1.hdf5: 'action' has shape \(30, 16\), expected \(T, 14\)"):
        dm.setup()
    trunc = tmp_path / "trunc"
    trunc.mkdir()
    write_act_file(trunc / "episode_0.hdf5")
    data = (tmp_path / "episode_0.hdf5").read_bytes()
    (trunc / "episode_1.hdf5").write_bytes(data[: len(data) // 2])
    dm = EpisodeDataModule(str(trunc), lowdim_keys=["qpos"], val_fraction=0)
    with pytest.raises(OSError, match=r"episode_1.hdf5: .*truncated"):
        dm.setup()


def test_cached_frozen_features_match_live_frames(tmp_path):
    from mtil.module import MTILModule
    from mtil.nn import BackboneConfig, EncoderConfig

    for i in range(3):
        write_act_file(tmp_path / f"episode_{i}.hdf5", T=12)
    dm = ACTDataModule(str(tmp_path), cameras=["top"], generate=False, num_episodes=3, batch_size=3, val_fraction=0,
                       cache_features=True)
    dm.setup()
    m = MTILModule(dm.obs_spec, dm.action_dim, chunk_size=4, backbone=BackboneConfig(d_model=16, n_layers=1, d_state=8, headdim=8),
                   encoder=EncoderConfig(frozen=True, image_features=8, lowdim_hidden=16)).eval()
    m.policy.normalizer.set_stats(dm.stats)
    live = next(iter(dm.train_dataloader()))
    dm.attach_feature_cache(m.policy.encoder)
    cached = next(iter(dm.train_dataloader()))
    assert cached[OBS]["top"].shape == (3, 12, m.policy.encoder.images["top"].feature_dim)
    assert len(list((tmp_path / "feature_cache").glob("*/episode_*.npy"))) == 3
    with torch.no_grad():
        a, _ = m.policy(live[OBS])
        b, _ = m.policy(cached[OBS], cached=["top"])  # a named option, not a guess from the shape
    assert (a - b).abs().max() < 5e-3  # fp16 storage of the features
    with pytest.raises(ValueError, match="frozen"):
        m2 = MTILModule(dm.obs_spec, dm.action_dim, chunk_size=4, backbone=BackboneConfig(d_model=16, n_layers=1, d_state=8, headdim=8))
        dm.attach_feature_cache(m2.policy.encoder)


def test_region_of_interest_is_the_same_crop_in_generation_and_rollouts(tmp_path):
    from mtil.envs.aloha import AlohaEnv

    roi = [10, 20, 24, 32]
    whole = AlohaEnv("sim_transfer_cube", cameras=("top",), height=48, width=64, fast_render=True)
    part = AlohaEnv("sim_transfer_cube", cameras=("top",), height=48, width=64, fast_render=True, roi=roi)
    full, crop = whole.reset(seed=5)[0]["top"], part.reset(seed=5)[0]["top"]
    assert crop.shape == (3, 24, 32) == part.observation_space["top"].shape
    np.testing.assert_array_equal(crop, full[:, 10:34, 20:52])
    whole.close()
    part.close()
    with pytest.raises(ValueError, match=r"roi \[40, 0, 24, 32\] must be .* inside the 48x64 frame"):
        AlohaEnv("sim_transfer_cube", cameras=("top",), height=48, width=64, roi=[40, 0, 24, 32])

    out = tmp_path / "roi"
    generate_act_episodes("sim_transfer_cube", 1, out, ("top",), 48, 64, seed=5, fast_render=True, roi=roi)
    dm = ACTDataModule(str(out), gen_height=48, gen_width=64, gen_roi=roi, fast_render=True, generate=False, num_episodes=1)
    assert dm.obs_spec["top"] == [3, 24, 32]
    with h5py.File(out / "episode_0.hdf5", "r") as f:
        np.testing.assert_array_equal(f["observations/images/top"][0], crop.transpose(1, 2, 0))
    env = dm.env_factory()()
    np.testing.assert_array_equal(env.reset(seed=5)[0]["top"], crop)  # rollouts observe what training saw
    # episodes written with another region (or whole frames) are refused, naming the file and both settings
    with pytest.raises(ValueError, match=r"episode_0.hdf5: its frames are region \[10, 20, 24, 32\], but data.gen_roi is None"):
        _ = ACTDataModule(str(out), gen_height=48, gen_width=64, generate=False, num_episodes=1).obs_spec
    with pytest.raises(ValueError, match=r"written with roi \[10, 20, 24, 32\], asked for \[0, 0, 24, 32\]"):
        generate_act_episodes("sim_transfer_cube", 2, out, ("top",), 48, 64, roi=[0, 0, 24, 32])


def test_torch_can_load_triton_after_an_environment_renders():
    """Loading triton (an optimiser's first step, torch.compile) after MuJoCo's EGL context exists used to end the
    process with a segmentation fault; the env modules load it first."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("triton") is None:
        pytest.skip("triton is not installed with this torch build: nothing can clash")
    code = ("from mtil.envs.aloha import AlohaEnv\n"
            "AlohaEnv('sim_transfer_cube', cameras=('top',), height=24, width=32).reset(seed=0)\n"
            "import torch\n"
            "p = torch.nn.Parameter(torch.zeros(1)); p.grad = torch.ones(1)\n"
            "torch.optim.Adam([p]).step()\n"
            "print('stepped', round(p.item(), 4))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "stepped -0.001" in out.stdout, out.stderr[-2000:]


def test_closing_an_environment_frees_its_gl_context_before_exit():
    """A dm_control context left to the garbage collector is freed at interpreter exit, after MuJoCo's own EGL
    context (robosuite's renderer, ``mujoco.Renderer``) has terminated the display: 'Exception ignored' tracebacks
    on stderr. ``close()`` frees it while the display is up; a second close does nothing."""
    import subprocess
    import sys

    code = ("from mtil.envs.aloha import AlohaEnv\n"
            "env = AlohaEnv('sim_transfer_cube', cameras=('top',), height=24, width=32)\n"
            "env.reset(seed=0); env.render()\n"
            "import mujoco\n"
            "m = mujoco.MjModel.from_xml_string(\"<mujoco><worldbody><geom size='1'/></worldbody></mujoco>\")\n"
            "r = mujoco.Renderer(m, 16, 16); r.update_scene(mujoco.MjData(m)); r.render(); r.close()\n"
            "env.close(); env.close()\n"
            "print('closed')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0 and "closed" in out.stdout, out.stderr[-2000:]
    assert "Exception ignored" not in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]
