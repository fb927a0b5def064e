"""Privileged-state scripted OSC policies for robosuite Lift, PickPlaceCan and NutAssemblySquare (delta
OSC_POSE, Panda).

Each policy is a list of phases: move the end effector to a point computed from the object pose, with the
gripper open (-1) or closed (+1), until close enough or a step budget runs out. Actions are proportional
position deltas in [-1, 1] (robosuite scales 1 to 5 cm per step); the gripper's yaw is held, or, for Square,
steered to grasp the nut's handle and to square the nut with the peg.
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
    yaw: Callable[[object], float] | None = None  # target gripper yaw (rad); None holds it


def wrap(angle: float) -> float:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def yaw_of(mat: np.ndarray) -> float:
    m = np.asarray(mat).reshape(3, 3)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def eef_yaw(env: object) -> float:
    return yaw_of(env.sim.data.site_xmat[env.robots[0].eef_site_id["right"]])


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


def square_phases(env: object) -> list[Phase]:
    """Grasp the square nut by its handle, square it with the peg (nut yaw to a multiple of 90 degrees), carry its
    centre over the peg and let go (about 81% of episodes succeed here: 100 of 120, and 200 of 246; only successes are kept)."""
    nut = env.nuts[0]
    nut_id = env.obj_body_id[nut.name]
    handle_id = env.sim.model.site_name2id(nut.important_sites["handle"])
    peg = np.asarray(env.sim.data.body_xpos[env.peg1_body_id]).copy()
    handle = lambda e: np.asarray(e.sim.data.site_xpos[handle_id])  # noqa: E731
    centre = lambda e: np.asarray(e.sim.data.body_xpos[nut_id])  # noqa: E731
    radial = handle(env) - centre(env)
    y0 = eef_yaw(env)
    grasp = y0 + wrap(np.arctan2(radial[1], radial[0]) - y0)
    if abs(wrap(grasp - y0)) > np.pi / 2:  # the gripper is symmetric: turn the short way
        grasp -= np.sign(wrap(grasp - y0)) * np.pi
    hold = lambda e: grasp  # noqa: E731
    square = lambda e: eef_yaw(e) - wrap(4 * yaw_of(e.sim.data.body_xmat[nut_id])) / 4  # noqa: E731
    offset: list[np.ndarray] = []

    def over_peg(height: float) -> Callable[[object], np.ndarray]:
        def target(e: object) -> np.ndarray:
            if not offset:  # the grasp offset, measured once the nut is squared
                offset.append((eef_pos(e) - centre(e)) * [1, 1, 0])
            return np.array([peg[0], peg[1], peg[2] + height]) + offset[0]
        return target

    return [
        Phase(lambda e: handle(e) + [0, 0, 0.08], OPEN, 0.01, 80, yaw=hold),
        Phase(lambda e: handle(e) + [0, 0, -0.005], OPEN, 0.006, 60, yaw=hold),
        Phase(eef_pos, CLOSED, 1.0, 15, min_steps=15, yaw=hold),
        Phase(lambda e: eef_pos(e) * [1, 1, 0] + [0, 0, peg[2] + 0.25], CLOSED, 0.02, 60, yaw=hold),
        Phase(eef_pos, CLOSED, 1.0, 40, yaw=square),
        Phase(over_peg(0.25), CLOSED, 0.01, 100, yaw=square),
        Phase(over_peg(0.12), CLOSED, 0.01, 60, yaw=square),
        Phase(eef_pos, OPEN, 1.0, 15, min_steps=15),
        Phase(lambda e: eef_pos(e) + [0, 0, 0.1], OPEN, 0.01, 30),
    ]


SCRIPTS: dict[str, Callable[[object], list[Phase]]] = {
    "Lift": lift_phases, "PickPlaceCan": can_phases, "NutAssemblySquare": square_phases,
}


def phase_action(env: object, phase: Phase, step: int, gain: float = 12.0) -> np.ndarray | None:
    """The OSC action of ``phase`` at its ``step``-th step, or None once the phase has reached its target."""
    delta = phase.target(env) - eef_pos(env)
    yaw_err = wrap(phase.yaw(env) - eef_yaw(env)) if phase.yaw is not None else 0.0
    if step >= phase.min_steps and np.linalg.norm(delta) < phase.tol and abs(yaw_err) < 0.05:
        return None
    action = np.zeros(env.action_dim)
    action[:3] = np.clip(gain * delta, -1.0, 1.0)
    action[5] = np.clip(3.0 * yaw_err, -1.0, 1.0)  # rotation about the base z axis
    action[-1] = phase.gripper
    return action


def scripted_actions(env: object, gain: float = 12.0) -> Iterator[np.ndarray]:
    """Yields OSC actions for ``env`` (the raw robosuite env, after reset) until its script ends."""
    name = type(env).__name__
    if name not in SCRIPTS:
        raise ValueError(f"no scripted policy for {name!r}; available: {sorted(SCRIPTS)}")
    for phase in SCRIPTS[name](env):
        for step in range(phase.max_steps):
            action = phase_action(env, phase, step, gain)
            if action is None:
                break
            yield action
    while True:  # hold still with the last gripper command
        action = np.zeros(env.action_dim)
        action[-1] = phase.gripper
        yield action
