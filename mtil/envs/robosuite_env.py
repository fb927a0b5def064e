"""Robosuite environments rebuilt from a Robomimic file's ``env_args``, with Robomimic's observation names.

- Controller configs of robosuite <= 1.4 files are converted with robosuite's own
  ``refactor_composite_controller_config``; robosuite 1.5 files pass through.
- Observation names follow Robomimic: ``object`` is robosuite's ``object-state``; camera frames
  ``<camera>_image`` are flipped upright (robosuite renders them upside down, Robomimic stores them upright)
  and returned as (3, H, W) uint8.
- Seeding: robosuite's placement samplers draw from NumPy's global generator, so ``reset(seed=s)`` seeds it.
- ``info["success"]`` is the task's own ``_check_success()``; an episode ends at success, as in Robomimic.
- ``info["stage_success"]``: the task's stages reached so far (``STAGES``), the last one the success, so a failed
  rollout says where it failed (Square: grasped the nut, lifted it, held it over the peg, success).
- ``env_args["fast_render"]`` (MTIL's own key, beside ``env_kwargs``; Robomimic's loaders ignore it): camera
  frames without shadows and reflections, the costly passes of MuJoCo's renderer on a CPU (the tasks' 4096²
  shadow map, and the scene drawn again mirrored in the reflective floor). Generation records it in the file's ``env_args``, so
  rollouts render as the demonstrations were.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from mtil.envs import headless_rendering, load_triton_before_egl

headless_rendering()  # before robosuite imports MuJoCo

# Robomimic's rollout horizons (ph datasets; mh uses 500, Transport mh 1100)
HORIZONS = {"Lift": 400, "PickPlaceCan": 400, "NutAssemblySquare": 400, "TwoArmTransport": 700, "ToolHang": 700}
ROBOSUITE_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE


def _stages(env: Any, obj: Any, body: int, z0: float) -> list[bool]:
    """Grasped, lifted 5 cm while grasped, and (Square) lifted with its centre within 2 cm of the peg's axis."""
    xyz = env.sim.data.body_xpos[body]
    grasped = bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=obj))
    lifted = float(xyz[2]) > z0 + 0.05
    if type(env).__name__ != "NutAssemblySquare":
        return [grasped, grasped and lifted]
    peg_xy = env.sim.data.body_xpos[env.peg1_body_id][:2]
    return [grasped, grasped and lifted, lifted and float(np.linalg.norm(xyz[:2] - peg_xy)) < 0.02]


# task -> (stage names before the success, the object they follow); a stage counts once reached
STAGES = {
    "Lift": (["grasp"], lambda e: e.cube),
    "PickPlaceCan": (["grasp", "lift"], lambda e: e.objects[e.object_id]),
    "NutAssemblySquare": (["grasp", "lift", "over peg"], lambda e: e.nuts[0]),
}


def image_keys(obs_keys: Sequence[str]) -> list[str]:
    return [k for k in obs_keys if k.endswith("_image")]


def make_robosuite_kwargs(env_args: Mapping[str, Any], obs_keys: Sequence[str], render: bool = False) -> dict[str, Any]:
    """``env_kwargs`` ready for ``robosuite.make``: new-style controllers, cameras as the observation keys need."""
    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

    kwargs = copy.deepcopy(dict(env_args.get("env_kwargs", {})))
    robots = kwargs.get("robots", ["Panda"])
    robots = [robots] if isinstance(robots, str) else list(robots)
    if "controller_configs" in kwargs:
        kwargs["controller_configs"] = refactor_composite_controller_config(kwargs["controller_configs"], robots[0], ["right"])
    cams = [k[: -len("_image")] for k in image_keys(obs_keys)]
    kwargs.update(has_renderer=False, ignore_done=True, use_object_obs=True, use_camera_obs=bool(cams),
                  has_offscreen_renderer=bool(cams) or render)
    if cams:
        kwargs["camera_names"] = cams
        kwargs.setdefault("camera_heights", 84)
        kwargs.setdefault("camera_widths", 84)
    for key in ("env_name", "type", "env_version", "env_lang"):
        kwargs.pop(key, None)
    return kwargs


class RobosuiteEnv(gym.Env):
    """Gymnasium wrapper of a robosuite task with Robomimic's observation keys.

    Args:
        env_args: a Robomimic file's ``data.attrs["env_args"]`` (decoded): ``env_name``, ``env_kwargs``.
        obs_keys: the observation keys to return (``robot0_eef_pos``, ``object``, ``agentview_image``, ...).
        horizon: step limit (default: Robomimic's for the task).
        render_mode: ``rgb_array`` makes ``render()`` return an upright ``agentview`` frame.

    ``env_args["fast_render"]``: frames without shadows and reflections (see the module's notes).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, env_args: Mapping[str, Any], obs_keys: Sequence[str], horizon: int | None = None,
                 render_mode: str | None = None) -> None:
        load_triton_before_egl()
        import robosuite

        if "env_name" not in env_args:
            raise ValueError(f"env_args has no 'env_name' (keys: {sorted(env_args)})")
        self.env_name = env_args["env_name"]
        self.obs_keys, self.render_mode = list(obs_keys), render_mode
        self.fast_render = bool(env_args.get("fast_render", False))
        self.horizon = horizon or HORIZONS.get(self.env_name, 500)
        self._env = robosuite.make(self.env_name, **make_robosuite_kwargs(env_args, obs_keys, render_mode is not None))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self._env.action_dim,), np.float32)
        self.t = 0

    @property
    def sim(self) -> Any:
        return self._env.sim

    @property
    def raw(self) -> Any:
        return self._env

    def _format(self, raw: Mapping[str, Any]) -> dict[str, np.ndarray]:
        out = {}
        for k in self.obs_keys:
            src = "object-state" if k == "object" else k
            if src not in raw:
                raise KeyError(f"{self.env_name}: robosuite gives no observation {k!r} (has: {sorted(raw)})")
            v = np.asarray(raw[src])
            out[k] = np.ascontiguousarray(v[::-1].transpose(2, 0, 1)) if k.endswith("_image") else v.astype(np.float32)
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        if seed is not None:
            np.random.seed(seed % 2**32)
        raw = self._env.reset()
        if self._cheap_render() and image_keys(self.obs_keys):
            raw = self._env._get_observations(force_update=True)  # the first frame again, rendered as the rest
        self.t = 0
        self._reached: list[bool] = []
        if self.env_name in STAGES:
            names, obj = STAGES[self.env_name]
            self._tracked = obj(self._env)
            self._body = self.sim.model.body_name2id(self._tracked.root_body)  # looked up once, read every step
            self._z0 = float(self.sim.data.body_xpos[self._body][2])
            self._reached = [False] * len(names)
        return self._format(raw), {"success": False}

    def _cheap_render(self) -> bool:
        """With ``fast_render``, shadows and reflections off in the offscreen context (robosuite makes a new one at
        each hard reset); True when that changed a setting."""
        ctx = self.sim._render_context_offscreen
        if not self.fast_render or ctx is None:
            return False
        import mujoco

        flags = [mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION]
        changed = any(ctx.scn.flags[f] for f in flags)
        for f in flags:
            ctx.scn.flags[f] = 0
        return changed

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        raw, reward, _, _ = self._env.step(np.asarray(action, np.float64))
        self.t += 1
        success = bool(self._env._check_success())
        info = {"success": success}
        if self.env_name in STAGES:
            now = _stages(self._env, self._tracked, self._body, self._z0)[: len(self._reached)]
            self._reached = [a or b for a, b in zip(self._reached, now)]
            info["stage_success"] = [*self._reached, success]
        return self._format(raw), float(reward), success, self.t >= self.horizon and not success, info

    def render(self) -> np.ndarray:
        return self.sim.render(camera_name="agentview", height=128, width=128)[::-1]

    def close(self) -> None:
        self._env.close()
