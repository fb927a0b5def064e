"""Privileged-state scripted OSC policies for robosuite Lift and PickPlaceCan (delta OSC_POSE, Panda).

Each policy is a list of phases: move the end effector to a point computed from the object pose, with the
gripper open (-1) or closed (+1), until close enough or a step budget runs out. Actions are proportional
position deltas in [-1, 1] (robosuite scales 1 to 5 cm per step); orientation is held.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

OPEN, CLOSED = -1.0, 1.0


@dataclass
class Phase:
    target: Callable[[object], np.ndarray]  # raw robosuite env -> end-effector target (3,)
    gripper: float
    tol: float = 0.01
    max_steps: int = 80
    min_steps: int = 0


def eef_pos(env: object) -> np.ndarray:
    return np.asarray(env.sim.data.site_xpos[env.robots[0].eef_site_id["right"]])


def body_pos(env: object, body: str) -> np.ndarray:
    return np.asarray(env.sim.data.body_xpos[env.sim.model.body_name2id(body)])


def lift_phases(env: object) -> list[Phase]:
    cube = lambda e: body_pos(e, e.cube.root_body)  # noqa: E731
    start = cube(env).copy()
    return [
        Phase(lambda e: cube(e) + [0, 0, 0.08], OPEN, 0.01, 60),
        Phase(lambda e: cube(e) + [0, 0, -0.005], OPEN, 0.006, 50),
        Phase(lambda e: eef_pos(e), CLOSED, 1.0, 15, min_steps=15),
        Phase(lambda e: start + [0, 0, 0.2], CLOSED, 0.01, 120),
    ]


def can_phases(env: object) -> list[Phase]:
    can = lambda e: body_pos(e, e.objects[e.object_id].root_body)  # noqa: E731
    goal = np.asarray(env.target_bin_placements[env.object_id])
    return [
        Phase(lambda e: can(e) + [0, 0, 0.1], OPEN, 0.01, 80),
        Phase(lambda e: can(e) + [0, 0, 0.0], OPEN, 0.006, 60),
        Phase(lambda e: eef_pos(e), CLOSED, 1.0, 15, min_steps=15),
        Phase(lambda e: np.array([*eef_pos(e)[:2], goal[2] + 0.25]), CLOSED, 0.02, 60),
        Phase(lambda e: np.array([goal[0], goal[1], goal[2] + 0.25]), CLOSED, 0.015, 120),
        Phase(lambda e: np.array([goal[0], goal[1], goal[2] + 0.12]), CLOSED, 0.015, 40),
        Phase(lambda e: eef_pos(e), OPEN, 1.0, 20, min_steps=20),
    ]


SCRIPTS: dict[str, Callable[[object], list[Phase]]] = {"Lift": lift_phases, "PickPlaceCan": can_phases}


def scripted_actions(env: object, gain: float = 12.0) -> Iterator[np.ndarray]:
    """Yields OSC actions for ``env`` (the raw robosuite env, after reset) until its script ends."""
    name = type(env).__name__
    if name not in SCRIPTS:
        raise ValueError(f"no scripted policy for {name!r}; available: {sorted(SCRIPTS)}")
    for phase in SCRIPTS[name](env):
        for step in range(phase.max_steps):
            target = phase.target(env)
            delta = target - eef_pos(env)
            if step >= phase.min_steps and np.linalg.norm(delta) < phase.tol:
                break
            action = np.zeros(env.action_dim)
            action[:3] = np.clip(gain * delta, -1.0, 1.0)
            action[-1] = phase.gripper
            yield action
    while True:  # hold still with the last gripper command
        action = np.zeros(env.action_dim)
        action[-1] = phase.gripper
        yield action
