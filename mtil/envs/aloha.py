"""The simulated ALOHA tasks (bimanual ViperX in MuJoCo): ACT's ``sim_transfer_cube`` and ``sim_insertion``, and
the paper's ``sim_sequential_insertion`` (``mtil.envs.aloha_sequential``).

Built on the assets and task classes of the ``gym-aloha`` package, with dm_control. Two differences from its
``AlohaEnv``: the end-effector (mocap) variant is available for scripted demonstrations, and only the cameras
that are asked for are rendered, at the asked size, with cheap render settings (no shadows, no multisampling:
~22 ms instead of ~117 ms per 480x640 frame on a CPU). Object poses are set per episode from a seed, never
through gym-aloha's module-level ``BOX_POSE``.

Observations: {"qpos": (14,), "qvel": (14,), "env_state": (7,) cube or (14,) peg + socket or (7,) the sequential
task's peg, <camera>: (3, H, W) uint8}. Actions (joint mode): 14 = per arm 6 joint targets + 1 normalised gripper
command (0 closed, 1 open). Reward is contact-based with maximum 4; ``info["success"]`` is ACT's criterion (max
reward 4 over the episode), ``info["final_success"]`` requires reward 4 at the current step (a cube touched and
dropped is not a success). In the sequential task the reward is the number of stages reached in order, and
``info["failure"]`` says what went wrong first (None while nothing has).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from mtil.envs import aloha_sequential as seq, headless_rendering, load_triton_before_egl

headless_rendering()  # before MuJoCo is imported (here: lazily, in AlohaEnv)

TASKS = ("sim_transfer_cube", "sim_insertion", seq.TASK)
EPISODE_LEN = 400  # ACT: 400 steps of DT = 0.02 s for both scripted tasks
TASK_LEN = {"sim_transfer_cube": EPISODE_LEN, "sim_insertion": EPISODE_LEN, seq.TASK: seq.EPISODE_LEN}
MAX_REWARD = 4
ENV_STATE_DIM = {"sim_transfer_cube": 7, "sim_insertion": 14, seq.TASK: 7}


def sample_object_poses(task: str, seed: int) -> np.ndarray:
    """Object pose(s) at reset, from ACT's fixed ranges (gym-aloha's samplers, seeded)."""
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    if task == "sim_transfer_cube":
        return sample_box_pose(seed)
    if task == seq.TASK:
        return seq.sample_peg_pose(seed)
    return np.concatenate(sample_insertion_pose(seed))


def check_roi(roi: Sequence[int] | None, height: int, width: int) -> list[int] | None:
    """``roi`` as [top, left, height, width] inside a ``height`` x ``width`` frame (the form episodes record it
    in), or a ValueError naming it."""
    if roi is None:
        return None
    box = [int(v) for v in roi]
    if len(box) != 4 or min(box) < 0 or min(box[2:]) < 1 or box[0] + box[2] > height or box[1] + box[3] > width:
        raise ValueError(f"roi {list(roi)} must be [top, left, height, width] inside the {height}x{width} frame")
    return box


def fast_render_settings(physics: Any) -> None:
    physics.model.vis.quality.shadowsize = 0
    physics.model.vis.quality.offsamples = 0


def fix_mocap_welds(physics: Any) -> None:
    """MuJoCo >= 3 softens weld constraints per body (MuJoCo issue 1483), so the grippers' orientation barely
    tracks the mocap bodies and scripted grasps fail. Making the rotational inverse weight of both gripper links
    equal to the translational one restores tracking (used in the end-effector physics only)."""
    for side in ("left", "right"):
        body = physics.model.name2id(f"vx300s_{side}/gripper_link", "body")
        physics.model.body_invweight0[body, 1] = physics.model.body_invweight0[body, 0]


def _make_tasks():
    """Task classes on top of gym-aloha's, created lazily so that importing this module needs no simulator."""
    from gym_aloha.tasks import sim, sim_end_effector

    class _CameraMixin:
        cameras: Sequence[str] = ()
        height, width = 480, 640
        roi: list[int] | None = None
        object_poses: np.ndarray | None = None

        def get_observation(self, physics):  # only what is asked for
            obs = {"qpos": self.get_qpos(physics), "qvel": self.get_qvel(physics),
                   "env_state": physics.data.qpos.copy()[16:], "images": {}}
            for cam in self.cameras:
                frame = physics.render(height=self.height, width=self.width, camera_id=cam)
                if self.roi is not None:
                    top, left, h, w = self.roi
                    frame = np.ascontiguousarray(frame[top : top + h, left : left + w])
                obs["images"][cam] = frame
            if hasattr(physics.data, "mocap_pos") and physics.model.nmocap:
                obs["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
                obs["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
                obs["gripper_ctrl"] = physics.data.ctrl.copy()
            return obs

    class _StagesMixin:
        """The sequential task's reward: stages reached in order, tracked from contacts."""

        task_name: str
        tracker: seq.StageTracker | None = None

        def sequential_reward(self, physics) -> float | None:
            if self.task_name != seq.TASK:
                return None
            return float(self.tracker.update(seq.touching(physics), physics.named.data.qpos["peg_joint"].copy()))

    class JointTask(_CameraMixin, _StagesMixin, sim.TransferCubeTask):
        def __init__(self, task: str, random=None):
            super().__init__(random=random)
            self.task_name = task

        def initialize_episode(self, physics):
            from gym_aloha.constants import START_ARM_POSE

            self.tracker = seq.StageTracker()
            with physics.reset_context():
                physics.named.data.qpos[:16] = START_ARM_POSE
                np.copyto(physics.data.ctrl, START_ARM_POSE)
                physics.named.data.qpos[-ENV_STATE_DIM[self.task_name]:] = self.object_poses
            sim.BimanualViperXTask.initialize_episode(self, physics)

        def get_reward(self, physics):
            reward = self.sequential_reward(physics)
            if reward is not None:
                return reward
            cls = sim.TransferCubeTask if self.task_name == "sim_transfer_cube" else sim.InsertionTask
            return cls.get_reward(self, physics)

    class EETask(_CameraMixin, _StagesMixin, sim_end_effector.TransferCubeEndEffectorTask):
        def __init__(self, task: str, random=None):
            super().__init__(random=random)
            self.task_name = task

        def initialize_episode(self, physics):
            self.tracker = seq.StageTracker()
            self.initialize_robots(physics)
            n_obj = ENV_STATE_DIM[self.task_name]
            np.copyto(physics.data.qpos[16 : 16 + n_obj], self.object_poses)
            sim_end_effector.BimanualViperXEndEffectorTask.initialize_episode(self, physics)

        def get_reward(self, physics):
            reward = self.sequential_reward(physics)
            if reward is not None:
                return reward
            cls = (sim_end_effector.TransferCubeEndEffectorTask if self.task_name == "sim_transfer_cube"
                   else sim_end_effector.InsertionEndEffectorTask)
            return cls.get_reward(self, physics)

    return JointTask, EETask


class AlohaEnv(gym.Env):
    """Gymnasium wrapper of one ALOHA task in joint (``mode="joint"``) or end-effector (``mode="ee"``) control.

    Args:
        task: one of ``TASKS``.
        cameras: cameras rendered into the observation (``top``, ``angle``, ``left_pillar``, ...); none for low-dim.
        height, width: camera resolution.
        roi: (top, left, height, width): the region of the rendered frame that is observed (e.g. the table under
            the top camera: more pixels on the objects for the same encoder cost); None: the whole frame.
        mode: ``joint`` (the benchmark and its rollouts) or ``ee`` (mocap control for scripted demonstrations).
        render_mode: ``rgb_array`` makes ``render()`` return the ``top`` camera (for videos).
        horizon: steps per episode (None: the task's, ``TASK_LEN``).
        fast_render: cheaper frames (no shadows, no multisampling); the default renders as ACT's recordings do.
            Training data and rollouts must use the same setting (the ACT data module passes its own).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, task: str = "sim_transfer_cube", cameras: Sequence[str] = (), height: int = 480, width: int = 640,
                 mode: Literal["joint", "ee"] = "joint", render_mode: str | None = None, horizon: int | None = None,
                 fast_render: bool = False, roi: Sequence[int] | None = None) -> None:
        if task not in TASKS:
            raise ValueError(f"AlohaEnv: task must be one of {TASKS}, got {task!r}")
        roi = check_roi(roi, height, width)
        load_triton_before_egl()
        from dm_control import mujoco
        from dm_control.rl import control
        from gym_aloha.constants import ASSETS_DIR, DT

        self.task_name, self.mode, self.render_mode = task, mode, render_mode
        self.horizon = horizon or TASK_LEN[task]
        self.cameras, self.height, self.width = list(cameras), height, width
        if task == seq.TASK:
            physics = mujoco.Physics.from_xml_string(seq.scene_xml(mode), assets=seq.scene_assets())
        else:
            stem = task.removeprefix("sim_")
            xml = ASSETS_DIR / (f"bimanual_viperx_end_effector_{stem}.xml" if mode == "ee" else f"bimanual_viperx_{stem}.xml")
            physics = mujoco.Physics.from_xml_path(str(xml))
        if fast_render:
            fast_render_settings(physics)
        if mode == "ee":
            fix_mocap_welds(physics)
        joint_cls, ee_cls = _make_tasks()
        self._task = (ee_cls if mode == "ee" else joint_cls)(task)
        self._task.cameras, self._task.height, self._task.width, self._task.roi = self.cameras, height, width, roi
        self.roi = roi
        obs_h, obs_w = (roi[2], roi[3]) if roi is not None else (height, width)
        self._env = control.Environment(physics, self._task, float("inf"), control_timestep=DT, flat_observation=False)
        spaces = {"qpos": gym.spaces.Box(-np.inf, np.inf, (14,), np.float32),
                  "qvel": gym.spaces.Box(-np.inf, np.inf, (14,), np.float32),
                  "env_state": gym.spaces.Box(-np.inf, np.inf, (ENV_STATE_DIM[task],), np.float32)}
        spaces.update({c: gym.spaces.Box(0, 255, (3, obs_h, obs_w), np.uint8) for c in self.cameras})
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (14 if mode == "joint" else 16,), np.float32)
        self.raw_obs: dict[str, Any] = {}

    @property
    def physics(self) -> Any:
        return self._env.physics

    def _format(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        self.raw_obs = raw
        obs = {"qpos": raw["qpos"].astype(np.float32), "qvel": raw["qvel"].astype(np.float32),
               "env_state": raw["env_state"].astype(np.float32)}
        for cam in self.cameras:
            obs[cam] = np.ascontiguousarray(raw["images"][cam].transpose(2, 0, 1))
        return obs

    def _info(self, reward: float) -> dict[str, Any]:
        info = {"success": self.max_reward >= MAX_REWARD, "final_success": reward >= MAX_REWARD,
                "max_reward": self.max_reward,
                "stage_success": [self.max_reward >= k for k in range(1, MAX_REWARD + 1)]}
        if self.task_name == seq.TASK:
            info["failure"] = self._task.tracker.reason() if self._task.tracker is not None else None
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        poses = (options or {}).get("object_poses")
        self._task.object_poses = np.asarray(poses) if poses is not None else sample_object_poses(
            self.task_name, int(self.np_random.integers(2**31)) if seed is None else seed)
        self.t, self.max_reward = 0, 0.0
        ts = self._env.reset()
        return self._format(ts.observation), self._info(0.0)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        ts = self._env.step(np.asarray(action, np.float64))
        reward = float(ts.reward or 0.0)
        self.t += 1
        self.max_reward = max(self.max_reward, reward)
        truncated = self.t >= self.horizon
        return self._format(ts.observation), reward, False, truncated, self._info(reward)

    def render(self) -> np.ndarray:
        return self.physics.render(height=240, width=320, camera_id="top")

    def close(self) -> None:
        """Free the simulator and its rendering contexts now, while the EGL display is still up (left to the
        garbage collector, dm_control frees them at interpreter exit, after MuJoCo may have terminated the
        display). The environment cannot be stepped after it; a second close does nothing."""
        if getattr(self, "_env", None) is not None:
            self._env.physics.free()
            self._env = None
