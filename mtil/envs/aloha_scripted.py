"""Scripted ALOHA demonstrations, as ACT's ``record_sim_episodes.py`` makes them (Zhao et al. 2023, App. A).

1. From the object pose at reset, build ACT's time-indexed waypoints (position, orientation, gripper) for each
   gripper and interpolate them as ACT does; roll them out for 400 steps in the end-effector (mocap) env.
2. The joint trajectory is the 401 joint positions of that rollout, reset included, with the gripper entries
   replaced by the normalised gripper commands: ``action[0]`` is the start pose.
3. Replay all 401 in the joint-space environment with the same object pose; store the first 400 (action,
   observation) pairs; an episode counts only if the replay reaches the maximum reward (4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mtil.envs import aloha_sequential as seq
from mtil.envs.aloha import EPISODE_LEN, MAX_REWARD, TASK_LEN, AlohaEnv


def _quat(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, np.float64), np.deg2rad(degrees))
    return q


def _mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    import mujoco

    out = np.zeros(4)
    mujoco.mju_mulQuat(out, q1, q2)
    return out


@dataclass
class Waypoint:
    t: int
    xyz: np.ndarray
    quat: np.ndarray
    gripper: float  # normalised: 0 closed, 1 open


def interpolate(waypoints: list[Waypoint], t: int) -> np.ndarray:
    """(8,) mocap target at step t with ACT's arithmetic (``scripted_policy.BasePolicy``): between the last
    waypoint at or before t and the next one, position, quaternion and gripper each linear, with ACT's
    ``t_frac = (t - t0) / (t1 - t0)`` and without renormalising the quaternion, so the targets equal ACT's
    (``benchmarks/act_reference.py`` checks them against the targets ACT's own script computes)."""
    i = max(k for k, w in enumerate(waypoints) if w.t <= t)
    a, b = waypoints[i], waypoints[min(i + 1, len(waypoints) - 1)]
    frac = (t - a.t) / (b.t - a.t) if b.t > a.t else 0.0  # ACT never asks past its last waypoint
    return np.concatenate([a.xyz + (b.xyz - a.xyz) * frac, a.quat + (b.quat - a.quat) * frac,
                           [a.gripper + (b.gripper - a.gripper) * frac]])


def transfer_cube_waypoints(cube_xyz: np.ndarray, left0: np.ndarray, right0: np.ndarray) -> tuple[list[Waypoint], list[Waypoint]]:
    """ACT's ``PickAndTransferPolicy``: the right gripper picks the cube and hands it to the left one above the
    table's centre (the times, offsets and orientations are ACT's)."""
    meet = np.array([0.0, 0.5, 0.25])
    pick_right = _mul(right0[3:], _quat((0, 1, 0), -60))
    meet_left = _quat((1, 0, 0), 90)
    upright = np.array([1.0, 0, 0, 0])
    left = [
        Waypoint(0, left0[:3], left0[3:], 0), Waypoint(100, meet + [-0.1, 0, -0.02], meet_left, 1),
        Waypoint(260, meet + [0.02, 0, -0.02], meet_left, 1), Waypoint(310, meet + [0.02, 0, -0.02], meet_left, 0),
        Waypoint(360, meet + [-0.1, 0, -0.02], upright, 0), Waypoint(EPISODE_LEN, meet + [-0.1, 0, -0.02], upright, 0),
    ]
    right = [
        Waypoint(0, right0[:3], right0[3:], 0), Waypoint(90, cube_xyz + [0, 0, 0.08], pick_right, 1),
        Waypoint(130, cube_xyz + [0, 0, -0.015], pick_right, 1), Waypoint(170, cube_xyz + [0, 0, -0.015], pick_right, 0),
        Waypoint(200, meet + [0.05, 0, 0], pick_right, 0), Waypoint(220, meet, pick_right, 0),
        Waypoint(310, meet, pick_right, 1), Waypoint(360, meet + [0.1, 0, 0], pick_right, 1),
        Waypoint(EPISODE_LEN, meet + [0.1, 0, 0], pick_right, 1),
    ]
    return left, right


def insertion_waypoints(peg_xyz: np.ndarray, socket_xyz: np.ndarray, left0: np.ndarray, right0: np.ndarray) -> tuple[list[Waypoint], list[Waypoint]]:
    """ACT's ``InsertionPolicy``: the left gripper lifts the socket, the right one the peg; they meet and the peg
    goes in. As in ACT, both pick orientations start from the *right* gripper's initial orientation."""
    meet = np.array([0.0, 0.5, 0.15])
    lift_right = 0.00715
    pick_left = _mul(right0[3:], _quat((0, 1, 0), 60))
    pick_right = _mul(right0[3:], _quat((0, 1, 0), -60))
    left = [
        Waypoint(0, left0[:3], left0[3:], 0), Waypoint(120, socket_xyz + [0, 0, 0.08], pick_left, 1),
        Waypoint(170, socket_xyz + [0, 0, -0.03], pick_left, 1), Waypoint(220, socket_xyz + [0, 0, -0.03], pick_left, 0),
        Waypoint(285, meet + [-0.1, 0, 0], pick_left, 0), Waypoint(340, meet + [-0.05, 0, 0], pick_left, 0),
        Waypoint(EPISODE_LEN, meet + [-0.05, 0, 0], pick_left, 0),
    ]
    right = [
        Waypoint(0, right0[:3], right0[3:], 0), Waypoint(120, peg_xyz + [0, 0, 0.08], pick_right, 1),
        Waypoint(170, peg_xyz + [0, 0, -0.03], pick_right, 1), Waypoint(220, peg_xyz + [0, 0, -0.03], pick_right, 0),
        Waypoint(285, meet + [0.1, 0, lift_right], pick_right, 0), Waypoint(340, meet + [0.05, 0, lift_right], pick_right, 0),
        Waypoint(EPISODE_LEN, meet + [0.05, 0, lift_right], pick_right, 0),
    ]
    return left, right


HANDOVER = np.array([0.0, 0.5, 0.22])  # the peg's centre during the handover (sequential insertion)
READY = np.array([0.10, 0.5, 0.22])  # the peg's centre while the right arm holds the ready pose
LEFT_REST = np.array([-0.22, 0.5, 0.27])  # where the left gripper waits after the handover
# Grasp targets (mocap target - peg centre): a gripper pitched 60 degrees down closes on what lies at its target's
# x and ~1 cm below it, as ACT's picks (the target 3 cm below a pose sampled 4 cm above the resting peg).
LEFT_GRASP = np.array([-0.05, 0.0, 0.0])  # the left gripper takes the peg's -x half; 1 cm lower than ACT's
# pick because the joint-space replay holds the fingers ~7 mm higher than the end-effector rollout did
RIGHT_GRASP = np.array([0.05, 0.0, 0.01])  # the right one its +x half
HANDOVER_T = 235  # the peg has come to rest in the left gripper: the right gripper aims at where it is
REPLAN_T = 330  # both arms reach their hold targets (the soft weld settles over the next ~15 steps)
# How much lower the approach to each socket aims (the waypoint outside it and the press alike). Measured on the
# joint replays of 150 demonstrations without it: the peg's end reached socket B's mouth 12.4 mm above the sleeve's
# axis (5-95%: 11.4-13.2; socket A 9.0), where ~13 mm is the most that still goes in, and policies that aimed 2-3 mm
# higher hit the rim and let go of the peg outside it (counted "dropped the peg after stage 3" then, "let go of
# the peg short of socket B" now).
SOCKET_AIM_DZ = {"a": 0.0, "b": -0.010}
# The version of each task's scripted demonstrations, stored with every generated episode; raised whenever a change
# makes the script write different episodes, so that a directory of older ones is not trained on unknowingly.
# sim_sequential_insertion: 2 = SOCKET_AIM_DZ (session 25); 3 = the peg's torsional friction 1.0 and the resting
# left arm's held targets (session 26).
SCRIPT_VERSION = {seq.TASK: 3}


def sequential_insertion_waypoints(peg_xyz: np.ndarray, left0: np.ndarray, right0: np.ndarray, holds: tuple[int, int],
                                   peg_at_handover: np.ndarray | None = None,
                                   held: np.ndarray | None = None) -> tuple[list[Waypoint], list[Waypoint]]:
    """The sequential-insertion demonstration: the left gripper picks the peg at its -x half and lifts it to the
    handover point; the right gripper takes its +x half, the left lets go and moves back to ``LEFT_REST``; the
    right arm holds the ready pose for ``holds[0]`` steps, inserts the peg into socket A (towards -x), comes back
    to the same ready pose, holds it ``holds[1]`` steps, inserts the peg into socket B and lets go. Orientations
    are ACT's pick orientations; both arms are still from step ``REPLAN_T`` to the end of the first hold.

    Closed loop where a grasp leaves the peg somewhere else than planned (as a teleoperator would look):
    ``peg_at_handover`` is the peg's centre at ``HANDOVER_T`` (the right gripper grasps it there), ``held`` the
    right mocap target minus the peg's centre at the end of the first hold, when the arm has settled (the
    insertions are aimed with it); the defaults are the planned values, which the targets before those steps use."""
    pick_left = _mul(right0[3:], _quat((0, 1, 0), 60))
    pick_right = _mul(right0[3:], _quat((0, 1, 0), -60))
    above = np.array([0, 0, 0.11])
    left_meet = HANDOVER + LEFT_GRASP
    left = [
        Waypoint(0, left0[:3], left0[3:], 0), Waypoint(90, peg_xyz + LEFT_GRASP + above, pick_left, 1),
        Waypoint(130, peg_xyz + LEFT_GRASP, pick_left, 1), Waypoint(160, peg_xyz + LEFT_GRASP, pick_left, 0),
        Waypoint(220, left_meet, pick_left, 0), Waypoint(275, left_meet, pick_left, 0),
        # the left arm rests in its pick orientation: turning the gripper back to its start orientation makes the soft
        # weld drift for ~150 steps, and the two holds would not look alike
        Waypoint(290, left_meet, pick_left, 1), Waypoint(300, left_meet + [-0.05, 0, 0.02], pick_left, 1),
        Waypoint(320, LEFT_REST, pick_left, 0), Waypoint(seq.EPISODE_LEN, LEFT_REST, pick_left, 0),
    ]
    meet = (HANDOVER if peg_at_handover is None else np.asarray(peg_at_handover, np.float64)) + RIGHT_GRASP
    hold = RIGHT_GRASP if held is None else np.asarray(held, np.float64)
    ready = READY + RIGHT_GRASP  # the same mocap target both times
    right = [Waypoint(0, right0[:3], right0[3:], 0), Waypoint(180, HANDOVER + RIGHT_GRASP + above, pick_right, 1),
             Waypoint(HANDOVER_T, meet + above, pick_right, 1), Waypoint(260, meet, pick_right, 1),
             Waypoint(275, meet, pick_right, 0), Waypoint(290, meet, pick_right, 0), Waypoint(REPLAN_T, ready, pick_right, 0)]
    to_ready = REPLAN_T - 290
    t = REPLAN_T + holds[0]
    for k, name in enumerate("ab"):
        socket = seq.SOCKETS[name]
        # the peg's -x end touches the pin when its centre is at pin end + peg half length; the target goes 12 mm
        # further and is held 20 steps because the soft mocap weld lags (~1 cm 15 steps after it stops), and 6 mm
        # lower because the peg rises ~6 mm as the arm reaches out (measured); pressing harder makes the joint
        # replay's stiff servos push the peg out of the grip
        contact = socket + [seq.PIN_HALF_LEN + seq.PEG_HALF[0], 0, 0]
        outside = contact + [seq.SLEEVE_HALF_LEN - seq.PIN_HALF_LEN + 0.04, 0, SOCKET_AIM_DZ[name]]
        press = contact + [-0.012, 0, -0.006 + SOCKET_AIM_DZ[name]] + hold
        # a pause outside the socket lets the weld's lag settle before going in
        right += [Waypoint(t, ready, pick_right, 0), Waypoint(t + 30, outside + hold, pick_right, 0),
                  Waypoint(t + 40, outside + hold, pick_right, 0), Waypoint(t + 65, press, pick_right, 0),
                  Waypoint(t + 85, press, pick_right, 0)]
        if k == 0:  # back out of socket A and to the same ready pose the same way as after the handover: the
            # joints' static friction (the waist's 50 N m against its servo's 800 N m/rad) makes where an arm stops
            # depend on where it came from
            right += [Waypoint(t + 110, outside + hold, pick_right, 0), Waypoint(t + 140, meet, pick_right, 0),
                      Waypoint(t + 140 + to_ready, ready, pick_right, 0)]
            t += 140 + to_ready + holds[1]
        else:  # leave the peg in socket B
            away = outside + hold + [0.03, 0, 0.05]
            right += [Waypoint(t + 95, press, pick_right, 1), Waypoint(t + 120, away, pick_right, 1),
                      Waypoint(seq.EPISODE_LEN, away, pick_right, 1)]
    return left, right


def sample_holds(seed: int) -> tuple[int, int]:
    """The two ready-pose holds of a sequential-insertion demonstration, 15-30 steps each (longer than a 10-step
    window), drawn from the episode's seed."""
    h = np.random.default_rng([seed, 16]).integers(15, 31, size=2)
    return int(h[0]), int(h[1])


def scripted_waypoints(task: str, object_poses: np.ndarray, left0: np.ndarray, right0: np.ndarray,
                       seed: int = 0) -> tuple[list[Waypoint], list[Waypoint]]:
    if task == "sim_transfer_cube":
        return transfer_cube_waypoints(object_poses[:3], left0, right0)
    if task == seq.TASK:
        return sequential_insertion_waypoints(object_poses[:3], left0, right0, sample_holds(seed))
    return insertion_waypoints(object_poses[:3], object_poses[7:10], left0, right0)


@dataclass
class Demonstration:
    qpos: np.ndarray  # (T, 14)
    qvel: np.ndarray  # (T, 14)
    env_state: np.ndarray  # (T, 7 or 14)
    action: np.ndarray  # (T, 14)
    images: dict[str, np.ndarray]  # camera -> (T, H, W, 3) uint8
    ee_max_reward: float
    max_reward: float
    final_reward: float
    stage: np.ndarray | None = None  # (T,) stages reached by each step (sequential insertion only)
    failure: str | None = None

    @property
    def success(self) -> bool:
        return self.max_reward >= MAX_REWARD


def generate_demonstration(task: str, seed: int, cameras: tuple[str, ...] = ("top",), height: int = 480, width: int = 640,
                           ee_env: AlohaEnv | None = None, joint_env: AlohaEnv | None = None,
                           object_poses: np.ndarray | None = None) -> Demonstration:
    """One scripted episode: end-effector rollout, then its joint-space replay (what gets stored). The object
    pose(s) come from ``seed`` unless ``object_poses`` gives them (e.g. the poses of an episode of ACT's)."""
    from gym_aloha.constants import PUPPET_GRIPPER_POSITION_CLOSE, PUPPET_GRIPPER_POSITION_OPEN

    ee_env = ee_env or AlohaEnv(task, mode="ee")
    joint_env = joint_env or AlohaEnv(task, cameras=cameras, height=height, width=width)
    ee_env.reset(seed=seed, options=None if object_poses is None else {"object_poses": object_poses})
    poses = ee_env._task.object_poses.copy()
    raw = ee_env.raw_obs
    left_wp, right_wp = scripted_waypoints(task, poses, raw["mocap_pose_left"], raw["mocap_pose_right"], seed)
    joints, grippers = [raw["qpos"].copy()], [raw["gripper_ctrl"].copy()]  # the reset's entry: action[0]
    length, seen, holds = TASK_LEN[task], {}, sample_holds(seed)
    for t in range(length):
        if task == seq.TASK and t in (HANDOVER_T, REPLAN_T + holds[0]):  # look where the peg is (the waypoints' doc)
            peg = ee_env.raw_obs["env_state"][:3]
            seen["handover" if t == HANDOVER_T else "held"] = peg.copy() if t == HANDOVER_T else ee_env.physics.data.mocap_pos[1] - peg
            left_wp, right_wp = sequential_insertion_waypoints(poses[:3], raw["mocap_pose_left"], raw["mocap_pose_right"],
                                                               holds, seen.get("handover"), seen.get("held"))
        ee_env.step(np.concatenate([interpolate(left_wp, t), interpolate(right_wp, t)]))
        joints.append(ee_env.raw_obs["qpos"].copy())
        grippers.append(ee_env.raw_obs["gripper_ctrl"].copy())
    ee_max = ee_env.max_reward
    traj = np.stack(joints).astype(np.float64)  # (401, 14), in float64 as ACT replays them
    ctrl = np.stack(grippers)
    norm = lambda x: (x - PUPPET_GRIPPER_POSITION_CLOSE) / (PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE)  # noqa: E731
    traj[:, 6], traj[:, 13] = norm(ctrl[:, 0]), norm(ctrl[:, 2])
    if task == seq.TASK:  # the left arm has let go and rests: its targets stay where they are at REPLAN_T, as the
        # end-effector rollout's joints creep ~0.01 rad more over the 200 steps between the holds (the soft weld settling)
        traj[REPLAN_T:, :6] = traj[REPLAN_T, :6]

    obs, _ = joint_env.reset(seed=seed, options={"object_poses": poses})
    rec: dict[str, list[Any]] = {"qpos": [], "qvel": [], "env_state": [], **{c: [] for c in cameras}}
    reward, stages = 0.0, []
    for t in range(len(traj)):  # all 401, as ACT (the last target only counts for the success check)
        if t < length:
            for k in rec:
                rec[k].append(obs[k] if k not in cameras else obs[k].transpose(1, 2, 0))
        obs, reward, *_, info = joint_env.step(traj[t])
        stages.append(joint_env.max_reward)  # stages reached once the action of step t has been applied
    traj = traj[:length]
    return Demonstration(
        qpos=np.stack(rec["qpos"]), qvel=np.stack(rec["qvel"]), env_state=np.stack(rec["env_state"]),
        action=traj.astype(np.float32), images={c: np.stack(rec[c]) for c in cameras},
        ee_max_reward=ee_max, max_reward=joint_env.max_reward, final_reward=reward,
        stage=np.asarray(stages[:length], np.int64) if task == seq.TASK else None, failure=info.get("failure"),
    )
