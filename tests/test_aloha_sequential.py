"""The sequential-insertion task: scene, scripted demonstrations, the stage detector, the ambiguous holds, rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mtil.envs import aloha_sequential as seq

pytestmark = pytest.mark.sim

# measured on seeds 0-49: the hold ends differ by at most 0.029 (a joint angle in rad or a quaternion entry) and
# the demonstrations' median step-to-step change of the largest entry is 0.012 (benchmarks/RESULTS.md)
HOLD_TOLERANCE = 0.03


@pytest.fixture(scope="module")
def demo():
    from mtil.envs.aloha_scripted import generate_demonstration

    return generate_demonstration(seq.TASK, 3, cameras=())


def peg_at(centre: np.ndarray) -> np.ndarray:
    return np.array([*centre, 1.0, 0.0, 0.0, 0.0])


def test_scripted_episode_reaches_the_four_stages_in_order(demo):
    assert demo.success and demo.failure is None
    assert demo.action.shape == (seq.EPISODE_LEN, 14) and demo.env_state.shape == (seq.EPISODE_LEN, 7)
    assert demo.stage.shape == (seq.EPISODE_LEN,) and demo.stage[0] == 0 and demo.stage[-1] == 4
    assert (np.diff(demo.stage) >= 0).all() and set(np.diff(demo.stage)) <= {0, 1}  # one stage at a time
    first = [int(np.argmax(demo.stage >= k)) for k in range(1, 5)]
    assert first == sorted(first) and len(set(first)) == 4


def test_scripted_insertions_enter_both_sleeves_with_room_to_spare(demo):
    """Where the peg's end crosses each socket's mouth, it is within 10 mm of the sleeve's axis (the limit that
    still goes in is ~13 mm; socket B was entered at 12.4 mm before ``SOCKET_AIM_DZ``, and policies missed it)."""
    for name, socket in seq.SOCKETS.items():
        rel = np.array([seq.peg_end(x) for x in demo.env_state]) - socket
        crossing = np.flatnonzero((np.abs(rel[:, 1]) < 0.005) & (np.abs(rel[:, 0] - seq.SLEEVE_HALF_LEN) < 0.005))
        assert len(crossing), f"the peg's end never reached socket {name}'s mouth"
        assert abs(rel[crossing[0], 2]) < 0.010, f"socket {name}: {rel[crossing[0], 2] * 1000:.1f} mm off the axis"


def test_stage_detector_on_hand_placed_pegs():
    from mtil.envs.aloha import AlohaEnv

    env = AlohaEnv(seq.TASK)
    env.reset(seed=0)
    deep = seq.PIN_HALF_LEN + seq.PEG_HALF[0] + 0.002  # the peg's end 2 mm short of the pin
    for name, socket in seq.SOCKETS.items():
        assert seq.socket_of_state(env.physics, peg_at(socket + [deep, 0, 0])) == name
        # at the sleeve's mouth, not in far enough
        assert seq.socket_of_state(env.physics, peg_at(socket + [deep + 0.02, 0, 0])) == "none"
    assert seq.socket_of_state(env.physics, peg_at([-0.18, 0.5, seq.PEG_HALF[2]])) == "none"  # on the table
    # beside socket A's mouth at the right depth but outside the sleeve in y
    assert seq.socket_of_state(env.physics, peg_at(seq.SOCKETS["a"] + [deep + 0.01, 0.06, 0])) == "none"
    env.close()


def test_stage_tracker_keeps_the_order_and_names_the_first_mistake():
    left = {frozenset(("peg", f)) for f in seq.FINGERS["left"]}
    right = {frozenset(("peg", f)) for f in seq.FINGERS["right"]}
    deep = seq.PIN_HALF_LEN + seq.PEG_HALF[0] + 0.002
    in_a, in_b, air = peg_at(seq.SOCKETS["a"] + [deep, 0, 0]), peg_at(seq.SOCKETS["b"] + [deep, 0, 0]), peg_at([0, 0.5, 0.2])
    t = seq.StageTracker()
    assert [t.update(left, air), t.update(right, air), t.update(right, in_b)] == [1, 2, 2]  # B before A: no stage
    assert t.failure == "went to socket B before A"
    assert [t.update(right, in_a), t.update(right, in_b)] == [3, 4] and t.reason() is None
    t = seq.StageTracker()
    assert t.update(right, air) == 0 and t.reason() == "the left gripper never lifted the peg"  # right first: nothing
    t.update(left, air)
    t.update(left | {frozenset(("peg", "table"))}, peg_at([0, 0.5, 0.01]))  # dragged along the table, still held
    assert t.failure is None
    t.update({frozenset(("peg", "table"))}, peg_at([0, 0.5, 0.01]))
    assert t.stage == 1 and t.reason() == "dropped the peg after stage 1"
    # after socket A, let go at socket B's mouth (the end against the rim, the peg tipped onto the table), or elsewhere
    rim = np.array([*(seq.SOCKETS["b"] + [seq.SLEEVE_HALF_LEN + seq.PEG_HALF[0] - 0.01, 0, -0.03]), 1.0, 0, 0, 0])
    for pose, reason in [(rim, "let go of the peg short of socket B"), (air, "dropped the peg after stage 3")]:
        t = seq.StageTracker()
        for contacts, peg in [(left, air), (right, air), (right, in_a)]:
            t.update(contacts, peg)
        t.update({frozenset(("peg", "table"))}, pose)
        assert t.stage == 3 and t.reason() == reason


def test_the_two_ready_pose_holds_look_alike(demo):
    from mtil.envs.aloha_scripted import REPLAN_T, sample_holds

    h1, h2 = sample_holds(3)
    assert 15 <= h1 <= 30 and 15 <= h2 <= 30  # longer than a 10-step window
    end1 = REPLAN_T + h1 - 1
    end2 = end1 + 1 + 180 + h2 - 1  # the second hold starts 180 steps after the first ends (sequential_insertion_waypoints)
    obs = np.concatenate([demo.qpos, demo.env_state], 1)
    assert demo.stage[end1] == 2 and demo.stage[end2] == 3
    assert np.abs(obs[end1] - obs[end2]).max() < HOLD_TOLERANCE
    # what differed the same way in every episode, and so told a memoryless policy which hold it was in, no longer
    # does (benchmarks/RESULTS.md §10; seed 3 before session 26: left arm 0.0059 rad, peg orientation 0.0129): the
    # resting left arm, and the peg's pitch after being pressed into socket A (the largest left is the right arm's
    # shoulder, which static friction stops either side of its target)
    diff = np.abs(obs[end1] - obs[end2])
    assert diff[:6].max() < 0.002, f"left arm: {diff[:6].max():.4f} rad"
    assert diff[17:].max() < 0.007, f"peg orientation: {diff[17:].max():.4f}"
    # while the peg is on its way between them, the observation is far from the hold's
    assert np.abs(obs[end1 + 60] - obs[end1]).max() > 10 * HOLD_TOLERANCE


def test_headless_rollout_logs_stages_and_failure_reasons():
    from mtil.envs.aloha import AlohaEnv
    from mtil.nn import BackboneConfig, EncoderConfig
    from mtil.policy import MTILPolicy
    from mtil.rollout import run_episodes, summarize

    policy = MTILPolicy({"qpos": [14], "env_state": [7]}, 14, chunk_size=4,
                        backbone=BackboneConfig(d_model=16, n_layers=1, d_state=8, headdim=8),
                        encoder=EncoderConfig(lowdim_hidden=16))
    policy.normalizer.set_stats({"action": {"mean": torch.zeros(14), "std": torch.full((14,), 1e-3)},
                                 "qpos": {"mean": torch.zeros(14), "std": torch.ones(14)},
                                 "env_state": {"mean": torch.zeros(7), "std": torch.ones(7)}})
    results, frames = run_episodes(policy, lambda render_mode=None: AlohaEnv(seq.TASK, render_mode=render_mode), [0, 1],
                                   max_steps=5, record_first=True)
    s = summarize(results)
    assert s["completed"] == 2 and s["errors"] == 0 and s["success_rate"] == 0.0
    assert s["stage_success"] == [0.0] * 4  # four stages logged, none reached in five steps
    assert s["failures"] == {"the left gripper never lifted the peg": 2}
    assert len(frames) == 6 and frames[0].shape == (240, 320, 3)


def test_episodes_of_an_older_script_are_refused(tmp_path):
    """Episodes generated before the script last changed (session 26: ``SCRIPT_VERSION``) are not trained on nor
    continued: the message names the file, both versions and what to do."""
    from datamodules.act import ACTDataModule
    from datamodules.episodes import episode_info, write_episode
    from datamodules.generate import generate_act_episodes
    from mtil.envs.aloha_scripted import SCRIPT_VERSION

    T, current = 5, SCRIPT_VERSION[seq.TASK]
    lowdim = {"qpos": np.zeros((T, 14)), "qvel": np.zeros((T, 14)), "env_state": np.zeros((T, 7))}

    def episode(directory, task, **stamp):
        directory.mkdir()
        write_episode(directory / "episode_0.hdf5", np.zeros((T, 14)), lowdim, info={"seed": 0, "task": task, **stamp})
        return ACTDataModule(str(directory), task=task, obs_mode="lowdim", generate=False, num_episodes=1)

    old = episode(tmp_path / "old", seq.TASK)  # written before the stamp existed: version 1
    with pytest.raises(ValueError, match=rf"episode_0.hdf5: written by version 1 of the {seq.TASK} script, this "
                                         rf"checkout's is {current} .*delete .*old to generate the episodes again"):
        _ = old.obs_spec
    with pytest.raises(ValueError, match="written by version 1"):
        generate_act_episodes(seq.TASK, 2, tmp_path / "old", cameras=())
    assert episode(tmp_path / "new", seq.TASK, script=current).obs_spec["env_state"] == [7]
    generate_act_episodes(seq.TASK, 1, tmp_path / "generated", cameras=())  # and the generator writes the stamp
    assert episode_info(tmp_path / "generated" / "episode_0.hdf5")["script"] == current
    # ACT's own tasks have not changed their script: their episodes without the stamp are read as before
    assert episode(tmp_path / "cube", "sim_transfer_cube").obs_spec["env_state"] == [7]
