"""Temporally ambiguous point-reaching tasks: the paper's memory claim, testable on a CPU in minutes.

A point agent moves in [-1, 1]^2 by velocity actions (clipped to ``speed`` per step); targets lie on a circle
around the home pose at random angles drawn per episode, and their positions are part of every observation.

- ``cue``: one target is marked by a one-hot cue during the first ``cue_steps`` steps only; for the next
  ``delay`` steps the agent waits at home, and every observation is identical whatever the cue was; then a go
  signal comes on and the agent must reach the cued target. Reaching another one ends the episode as a failure.
- ``sequence``: visit target 0, come back home and wait ``dwell`` steps, visit target 1, come back, ...
  At home the observation is the same whatever stage has been completed, so only history tells what is next
  (the paper's sequential-insertion task).

Observation: [agent x, y, target_1 x, y, ..., target_N x, y, cue one-hot (N), go flag], plus Gaussian noise on
the agent position if ``obs_noise`` > 0. ``info`` reports ``success``, ``stages_done`` and ``stage_success``.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np

HOME = np.zeros(2, dtype=np.float32)


class MemoryTaskEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: Literal["cue", "sequence"] = "cue",
        n_targets: int = 3,
        cue_steps: int = 3,
        delay: int = 20,
        dwell: int = 4,
        speed: float = 0.1,
        radius: float = 0.7,
        reach: float = 0.1,
        obs_noise: float = 0.0,
        horizon: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if task not in ("cue", "sequence"):
            raise ValueError(f"MemoryTaskEnv: task must be 'cue' or 'sequence', got {task!r}")
        if n_targets < 2 or cue_steps < 1 or delay < 0 or dwell < 1 or speed <= 0:
            raise ValueError(
                f"MemoryTaskEnv: need n_targets >= 2, cue_steps >= 1, delay >= 0, dwell >= 1, speed > 0; got "
                f"n_targets={n_targets}, cue_steps={cue_steps}, delay={delay}, dwell={dwell}, speed={speed}"
            )
        self.task, self.n_targets, self.cue_steps, self.delay, self.dwell = task, n_targets, cue_steps, delay, dwell
        self.speed, self.radius, self.reach, self.obs_noise = speed, radius, reach, obs_noise
        travel = int(np.ceil(radius / speed)) + 1
        expert_len = (cue_steps + delay + travel) if task == "cue" else n_targets * (2 * travel + dwell) + dwell
        self.horizon = horizon or int(expert_len * 1.5) + 10
        self.render_mode = render_mode
        obs_dim = 2 + 2 * n_targets + n_targets + 1
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-speed, speed, (2,), np.float32)

    # ---------------------------------------------------------------------------------------------------- core
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        rng = self.np_random
        angles = rng.uniform(0, 2 * np.pi) + np.arange(self.n_targets) * 2 * np.pi / self.n_targets
        angles = angles + rng.uniform(-0.3, 0.3, self.n_targets)  # irregular but well separated
        self.targets = (self.radius * np.stack([np.cos(angles), np.sin(angles)], -1)).astype(np.float32)
        self.cue = int(rng.integers(self.n_targets))
        self.pos = HOME.copy()
        self.t = 0
        self.stages_done = 0
        self.at_home_since = 0  # sequence: step at which the agent last arrived home
        self.going_home = False
        self.touched = False  # expert bookkeeping: reached the centre of the last completed target
        self.failed = False
        return self._obs(), self._info()

    @property
    def go(self) -> bool:
        return self.task == "sequence" or self.t >= self.cue_steps + self.delay

    def _obs(self) -> np.ndarray:
        pos = self.pos
        if self.obs_noise > 0:
            pos = pos + self.np_random.normal(0, self.obs_noise, 2).astype(np.float32)
        cue = np.zeros(self.n_targets, np.float32)
        if self.task == "cue" and self.t < self.cue_steps:
            cue[self.cue] = 1.0
        return np.concatenate([pos, self.targets.ravel(), cue, [float(self.go)]]).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        n_stages = 1 if self.task == "cue" else self.n_targets
        success = self.stages_done == n_stages
        return {
            "success": bool(success),
            "stages_done": int(self.stages_done),
            "stage_success": [i < self.stages_done for i in range(n_stages)],
            "failed": bool(self.failed),
        }

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.clip(np.asarray(action, np.float32).reshape(2), -self.speed, self.speed)
        self.pos = np.clip(self.pos + a, -1.0, 1.0).astype(np.float32)
        self.t += 1
        reward = 0.0
        near = np.linalg.norm(self.targets - self.pos, axis=-1) < self.reach
        if self.task == "cue":
            if near.any():
                hit = int(np.argmax(near))
                self.failed = hit != self.cue
                self.stages_done = int(not self.failed)
                reward = float(not self.failed)
        else:
            expected = self.stages_done
            if self.going_home and not self.touched:
                self.touched = bool(np.linalg.norm(self.pos - self.targets[self.stages_done - 1]) < 1e-4)
            if self.going_home:
                if np.linalg.norm(self.pos - HOME) < self.reach:
                    self.going_home = False
                    self.at_home_since = self.t
            elif near.any():
                hit = int(np.argmax(near))
                if hit == expected:
                    self.stages_done += 1
                    self.going_home = True
                    self.touched = False
                    reward = 1.0
                else:
                    self.failed = True
        info = self._info()
        terminated = info["success"] or self.failed
        truncated = self.t >= self.horizon and not terminated
        return self._obs(), reward, terminated, truncated, info

    # -------------------------------------------------------------------------------------------------- expert
    def expert_action(self) -> np.ndarray:
        """The scripted expert: privileged access to the cue and the stage counter."""
        if self.task == "cue":
            goal = self.targets[self.cue] if self.go else HOME
        elif self.going_home and not self.touched:
            # the stage counts on entering the target's radius, but the expert goes on to its centre, so the
            # demonstrations pass the boundary with a margin rather than turning exactly on it
            goal = self.targets[self.stages_done - 1]
        elif self.going_home:
            goal = HOME
        elif self.stages_done < self.n_targets and self.t - self.at_home_since >= self.dwell:
            goal = self.targets[self.stages_done]
        else:
            goal = HOME
        delta = goal - self.pos
        dist = float(np.linalg.norm(delta))
        step = delta if dist <= self.speed else delta / dist * self.speed
        return step.astype(np.float32)

    # -------------------------------------------------------------------------------------------------- render
    def render(self, size: int = 96) -> np.ndarray:
        img = np.full((size, size, 3), 255, np.uint8)
        yy, xx = np.mgrid[0:size, 0:size]

        def disc(p: np.ndarray, r: float, color: tuple[int, int, int]) -> None:
            cx, cy = (p[0] + 1) / 2 * (size - 1), (1 - (p[1] + 1) / 2) * (size - 1)
            img[(xx - cx) ** 2 + (yy - cy) ** 2 <= (r * size / 2) ** 2] = color

        disc(HOME, self.reach, (200, 200, 200))
        for i, p in enumerate(self.targets):
            cued = (self.task == "cue" and i == self.cue) or (self.task == "sequence" and i == self.stages_done)
            disc(p, self.reach, (230, 120, 30) if cued else (120, 120, 230))
        disc(self.pos, 0.05, (20, 160, 20) if self.go else (20, 20, 20))
        return img


def run_expert(env: MemoryTaskEnv, seed: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """One expert episode: (observations (T, D), actions (T, A), final info)."""
    obs, info = env.reset(seed=seed)
    observations, actions = [], []
    done = False
    while not done:
        action = env.expert_action()
        observations.append(obs)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    return np.stack(observations), np.stack(actions), info
