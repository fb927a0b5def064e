import numpy as np
import pytest

from mtil.envs.memory import MemoryTaskEnv, run_expert


@pytest.mark.parametrize("task", ["cue", "sequence"])
def test_seeded_determinism(task):
    env = MemoryTaskEnv(task)
    a = run_expert(env, 7)
    b = run_expert(MemoryTaskEnv(task), 7)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    c = run_expert(env, 8)
    assert not np.array_equal(a[0][0], c[0][0])


@pytest.mark.parametrize("kw", [dict(task="cue"), dict(task="cue", n_targets=5, delay=60), dict(task="cue", delay=1000),
                                dict(task="sequence"), dict(task="sequence", n_targets=4, dwell=10), dict(task="cue", obs_noise=0.02)])
def test_expert_always_succeeds(kw):
    env = MemoryTaskEnv(**kw)
    for seed in range(30 if kw.get("delay", 0) < 1000 else 3):
        obs, act, info = run_expert(env, seed)
        assert info["success"] and all(info["stage_success"]), (kw, seed)
        assert len(obs) <= env.horizon
    if kw.get("delay") == 1000:
        assert len(obs) > 1000  # horizons well past a thousand steps


def test_cue_observations_identical_after_cue():
    env = MemoryTaskEnv("cue", n_targets=3, cue_steps=3, delay=15)
    by_cue = {}
    seed = 0
    while len(by_cue) < 3:  # same layout seed, different cues: force the cue after reset
        env.reset(seed=123)
        env.cue = len(by_cue)
        obs_list = [env._obs()]
        for _ in range(3 + 15 - 1):
            o, *_ = env.step(env.expert_action())
            obs_list.append(o)
        by_cue[env.cue] = np.stack(obs_list)
        seed += 1
    first = by_cue[0]
    for c in (1, 2):
        assert not np.array_equal(first[:3], by_cue[c][:3])  # the cue is visible first ...
        assert np.array_equal(first[3:], by_cue[c][3:])  # ... then every observation is identical


def test_sequence_home_observation_identical_across_stages():
    env = MemoryTaskEnv("sequence", n_targets=3, dwell=4)
    obs, act, info = run_expert(env, 5)
    env.reset(seed=5)
    home_obs_by_stage = {}
    o = env._obs()
    for a in act:
        if np.linalg.norm(env.pos) < 1e-6:
            home_obs_by_stage.setdefault(env.stages_done, o)
        o, *_ = env.step(a)
    assert set(home_obs_by_stage) == {0, 1, 2}
    assert np.array_equal(home_obs_by_stage[0], home_obs_by_stage[1])
    assert np.array_equal(home_obs_by_stage[1], home_obs_by_stage[2])


def test_wrong_target_fails_and_bad_settings():
    env = MemoryTaskEnv("cue", delay=0)
    env.reset(seed=0)
    wrong = (env.cue + 1) % env.n_targets
    done, info = False, {}
    while not done:
        d = env.targets[wrong] - env.pos
        o, r, term, trunc, info = env.step(d / max(np.linalg.norm(d), 1e-9) * env.speed)
        done = term or trunc
    assert info["failed"] and not info["success"]
    with pytest.raises(ValueError, match="n_targets"):
        MemoryTaskEnv("cue", n_targets=1)
    env.reset(seed=1)
    assert env.render().shape == (96, 96, 3)
