"""Environments in worker processes: the protocol round-trips, and a dying or silent worker is reported."""

from __future__ import annotations

import io

import numpy as np
import pytest

from mtil.envs.env_server import decode, encode
from mtil.envs.memory import MemoryTaskEnv
from mtil.envs.remote import EnvWorkerDied, RemoteEnv, RemoteEnvFactory

FAKE = '''
import os, time
import numpy as np
import gymnasium as gym

class Fake(gym.Env):
    """Counts steps; dies with status 7 at step `die_at`; sleeps at step `hang_at`."""
    def __init__(self, die_at=-1, hang_at=-1, render_mode=None):
        self.observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (3,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        self.die_at, self.hang_at, self.t, self.horizon = die_at, hang_at, 0, 9
    def reset(self, seed=None, options=None):
        self.t = 0
        print("noise on stdout must not break the channel")
        return {"x": np.full(3, seed or 0, np.float32)}, {"seed": seed}
    def step(self, action):
        self.t += 1
        if self.t == self.die_at:
            os._exit(7)
        if self.t == self.hang_at:
            time.sleep(60)
        if np.asarray(action).shape != (2,):
            raise ValueError(f"bad action shape {np.asarray(action).shape}")
        return {"x": np.full(3, self.t, np.float32)}, float(action.sum()), self.t >= 3, False, {"success": self.t >= 3, "t": np.int64(self.t)}
'''


@pytest.fixture
def fake(tmp_path):
    path = tmp_path / "fake_env.py"
    path.write_text(FAKE)
    return f"{path}:Fake"


def test_message_encoding_round_trips_arrays_and_values():
    msg = {"op": "x", "value": [{"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.uint8(3)}, 1.5, None, "s", True]}
    back = decode(io.BytesIO(encode(msg)))
    np.testing.assert_array_equal(back["value"][0]["a"], msg["value"][0]["a"])
    assert back["value"][0]["a"].dtype == np.float32 and back["value"][1:] == [1.5, None, "s", True] and back["value"][0]["b"] == 3


def test_round_trip_reset_step_close_in_another_process(fake):
    env = RemoteEnv(fake)
    assert env.horizon == 9 and env.action_space.shape == (2,) and env.observation_space["x"].shape == (3,)
    obs, info = env.reset(seed=5)
    np.testing.assert_array_equal(obs["x"], np.full(3, 5, np.float32))
    assert info == {"seed": 5}
    for t in range(1, 4):
        obs, r, term, trunc, info = env.step(np.array([0.25, 0.5], np.float32))
        assert obs["x"][0] == t and r == 0.75 and info["t"] == t and term == (t >= 3)
    with pytest.raises(RuntimeError, match="bad action shape"):  # an exception in the env comes back, the worker lives
        env.step(np.zeros(5))
    env.reset(seed=1)
    pid = env.proc.pid
    env.close()
    assert env.proc.returncode == 0, pid


def test_a_real_environment_behaves_as_in_process():
    kwargs = dict(task="sequence", delay=5)
    local, remote = MemoryTaskEnv(**kwargs), RemoteEnvFactory("mtil.envs.memory:MemoryTaskEnv", kwargs)()
    a, _ = local.reset(seed=3)
    b, _ = remote.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        np.testing.assert_allclose(a["state"] if isinstance(a, dict) else a, b["state"] if isinstance(b, dict) else b)
        act = rng.uniform(-1, 1, 2).astype(np.float32)
        a, ra, *_ = local.step(act)
        b, rb, *_ = remote.step(act)
        assert ra == rb
    remote.close()


def test_a_dying_worker_is_reported_with_its_exit_status(fake):
    env = RemoteEnv(fake, {"die_at": 2})
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    with pytest.raises(EnvWorkerDied, match="exited with status 7"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(RuntimeError, match="No module named 'no_such_module_xyz'"):
        RemoteEnv("no_such_module_xyz:Env")  # cannot make the environment: reported, not hung
    with pytest.raises(EnvWorkerDied, match="cannot start"):
        RemoteEnv(fake, python="/nonexistent/python")


def test_a_worker_that_cannot_make_the_environment_is_ended_and_reaped():
    import gc

    import psutil

    before = {p.pid for p in psutil.Process().children()}
    with pytest.raises(RuntimeError, match="No module named 'no_such_module_xyz'"):
        RemoteEnv("no_such_module_xyz:Env")
    gc.collect()
    left = [(p.pid, p.status()) for p in psutil.Process().children() if p.pid not in before]
    assert not left, left  # neither running nor a zombie: a later memory reading of the tree would count it


def test_a_silent_worker_times_out_and_is_killed(fake):
    env = RemoteEnv(fake, {"hang_at": 1}, timeout_s=1.0)
    env.reset(seed=0)
    with pytest.raises(TimeoutError, match="did not answer within 1.0 s"):
        env.step(np.zeros(2, np.float32))
    assert env.proc.poll() is not None  # killed


def test_rollouts_run_through_workers(fake):
    from mtil.policy import MTILPolicy
    from mtil.nn.backbone import BackboneConfig
    from mtil.rollout import run_episodes

    policy = MTILPolicy({"x": [3]}, 2, 4, "full", BackboneConfig(d_model=16, n_layers=1, d_state=8, headdim=8))
    results, _ = run_episodes(policy, RemoteEnvFactory(fake), [0, 1, 2])
    assert [r.success for r in results] == [True] * 3 and [r.length for r in results] == [3] * 3
    results, _ = run_episodes(policy, RemoteEnvFactory(fake, {"die_at": 2}), [0, 1])
    assert all("status 7" in r.error for r in results)  # reported per episode, the rollout returns
