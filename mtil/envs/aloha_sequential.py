"""``sim_sequential_insertion``: the paper's sequential-insertion task (MTIL, Sec. V-D) on the simulated ALOHA.

One peg (Tube1, a 16 cm box lying along x) starts on the table on the left arm's side; two identical sockets
(Tube2 = socket A, Tube3 = socket B: ACT's sleeve-and-pin socket, open towards +x) stand on pedestals at fixed,
distinct places. Stages, reached in this order:

1. the left gripper holds the peg off the table;
2. the right gripper holds it and the left one does not (the handover);
3. the peg is inserted in socket A: its -x end inside the sleeve, within ``INSERT_SLACK`` of the pin (or touching it);
4. the same in socket B, after stage 3.

Between stages 2 and 3, and again between 3 and 4, the scripted demonstrations hold the right arm at the same
ready pose with the left arm at rest, so the observation at the end of the first hold equals the one at the end
of the second: only the history says whether socket A is done.

The scene is gym-aloha's bimanual ViperX (its assets, its arms and cameras) with these objects in place of
ACT's peg and socket. ``env_state`` is the peg's pose (7: position, quaternion).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

TASK = "sim_sequential_insertion"
EPISODE_LEN = 700  # the scripted episode ends its last motion by step 690 with the longest holds (30 + 30)
N_STAGES = 4
PEG_HALF = (0.08, 0.01, 0.01)
SOCKETS = {"a": np.array([-0.05, 0.38, 0.10]), "b": np.array([-0.05, 0.62, 0.10])}  # sleeve centres, world frame
SLEEVE_HALF_LEN, PIN_HALF_LEN, SLEEVE_INNER = 0.05, 0.03, 0.021
PEG_X_RANGE, PEG_Y_RANGE = (-0.22, -0.14), (0.47, 0.53)  # wider in y and the soft weld misses the grasp by >1 cm
INSERT_SLACK = 0.005  # how far short of the pin the peg's end may stop and count as inserted
FINGERS = {side: (f"vx300s_{side}/10_left_gripper_finger", f"vx300s_{side}/10_right_gripper_finger")
           for side in ("left", "right")}


def sample_peg_pose(seed: int) -> np.ndarray:
    """(7,) the peg's pose at reset: position uniform on the left arm's side of the table, lying along x."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(*PEG_X_RANGE), rng.uniform(*PEG_Y_RANGE)
    return np.array([x, y, PEG_HALF[2], 1.0, 0.0, 0.0, 0.0])


def _socket_xml(name: str, centre: np.ndarray) -> str:
    """ACT's sleeve (four plates, open along x; 3 mm wider inside than ACT's, 2.1 cm from the axis, for the joint
    replay's few-mm tracking error) and pin, fixed to the world on a pedestal."""
    l, pin, w, c = SLEEVE_HALF_LEN, PIN_HALF_LEN, SLEEVE_INNER + 0.002, SLEEVE_INNER + 0.004
    contact = 'condim="4" solimp="2 1 0.01" solref="0.01 1" friction="1 0.05 0.001"'
    plates = [("1", f"0 0 {-w}", f"{l} {c} 0.002"), ("2", f"0 0 {w}", f"{l} {c} 0.002"),
              ("3", f"0 {w} 0", f"{l} 0.002 {c}"), ("4", f"0 {-w} 0", f"{l} 0.002 {c}")]
    geoms = "\n".join(f'    <geom {contact} pos="{p}" size="{s}" type="box" name="socket_{name}-{i}" rgba="0 0 1 1"/>'
                      for i, p, s in plates)
    base = centre[2] - c
    return (f'<body name="socket_{name}" pos="{centre[0]} {centre[1]} {centre[2]}">\n{geoms}\n'
            f'    <geom {contact} pos="0 0 0" size="{pin} 0.01 0.01" type="box" name="pin_{name}" rgba="1 1 0 1"/>\n'
            f'    <geom pos="0 0 {-c - base / 2}" size="{l} {c} {base / 2}" type="box" name="pedestal_{name}" '
            f'rgba="0.5 0.5 0.5 1"/>\n</body>')


def scene_xml(mode: str) -> str:
    """The MJCF of the task: gym-aloha's insertion scene (end-effector or joint variant) with its peg and socket
    replaced by this task's peg and two fixed sockets."""
    from gym_aloha.constants import ASSETS_DIR

    stem = "bimanual_viperx_end_effector_insertion.xml" if mode == "ee" else "bimanual_viperx_insertion.xml"
    src = (ASSETS_DIR / stem).read_text()
    start, end = src.index('<body name="peg"'), src.index("</worldbody>")
    hx, hy, hz = PEG_HALF
    # torsional friction 200x ACT's peg: held 5 cm off-centre, the peg must not pivot in the fingers, nor tilt when pressed
    # into socket A, which would tell the two holds apart (at 0.2 it came out of A pitched ~1.4 degrees, in every episode)
    peg = (f'<body name="peg" pos="-0.18 0.5 {hz}">\n    <joint name="peg_joint" type="free" frictionloss="0.01"/>\n'
           '    <inertial pos="0 0 0" mass="0.05" diaginertia="0.002 0.002 0.002"/>\n'
           f'    <geom condim="4" solimp="2 1 0.01" solref="0.01 1" friction="1 1.0 0.0001" size="{hx} {hy} {hz}" '
           'type="box" name="peg" rgba="1 0 0 1"/>\n</body>')
    objects = "\n".join([peg, *(_socket_xml(n, c) for n, c in SOCKETS.items())])
    src = src[:start] + objects + "\n" + src[end:]
    return re.sub(r"<keyframe>.*?</keyframe>", "", src, flags=re.S)  # its keyframe has ACT's two free bodies


def scene_assets() -> dict[str, bytes]:
    """gym-aloha's meshes and included files, for ``Physics.from_xml_string``."""
    from gym_aloha.constants import ASSETS_DIR

    return {p.name: p.read_bytes() for p in ASSETS_DIR.iterdir() if p.is_file()}


def touching(physics: Any) -> set[frozenset[str]]:
    """Pairs of geom names in contact now."""
    out = set()
    model, data = physics.model, physics.data
    for i in range(data.ncon):
        c = data.contact[i]
        out.add(frozenset((model.id2name(c.geom1, "geom"), model.id2name(c.geom2, "geom"))))
    return out


def peg_end(peg_pose: np.ndarray) -> np.ndarray:
    """(3,) the world position of the peg's -x end (the end that goes into the sockets)."""
    w, x, y, z = peg_pose[3:7]
    axis = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])  # the body's x axis
    return peg_pose[:3] - PEG_HALF[0] * axis


def inserted(peg_pose: np.ndarray, socket: str) -> bool:
    """The peg's -x end is inside ``socket``'s sleeve, no further than ``INSERT_SLACK`` from its pin."""
    rel = peg_end(peg_pose) - SOCKETS[socket]
    return (PIN_HALF_LEN - 0.002 <= rel[0] <= PIN_HALF_LEN + INSERT_SLACK and abs(rel[1]) < SLEEVE_INNER
            and abs(rel[2]) < SLEEVE_INNER)


def at_mouth(peg_pose: np.ndarray, socket: str) -> bool:
    """The peg's -x end is in front of or just inside ``socket``'s sleeve (within 3 cm of its mouth, in line
    with it in y): where a peg lands that was let go against the rim instead of inserted."""
    rel = peg_end(peg_pose) - SOCKETS[socket]
    return 0 < rel[0] < SLEEVE_HALF_LEN + 0.03 and abs(rel[1]) < SLEEVE_INNER


@dataclass
class StageTracker:
    """The stages reached in order, from contacts, and the first thing that went wrong.

    ``update`` is called once per control step with the contacts and the peg's pose; ``stage`` is the number of
    stages reached (0-4).
    """

    stage: int = 0
    failure: str | None = None

    def update(self, pairs: set[frozenset[str]], peg_pose: np.ndarray) -> int:
        def peg_touches(prefix: str) -> bool:
            return any("peg" in p and any(n.startswith(prefix) for n in p if n != "peg") for p in pairs)

        def in_socket(name: str) -> bool:
            return peg_touches(f"pin_{name}") or inserted(peg_pose, name)

        held = {side: any(frozenset(("peg", f)) in pairs for f in FINGERS[side]) for side in FINGERS}
        on_table = frozenset(("peg", "table")) in pairs
        if self.stage == 0 and held["left"] and not on_table:
            self.stage = 1
        elif self.stage == 1 and held["right"] and not held["left"] and not on_table:
            self.stage = 2
        elif self.stage == 2 and in_socket("a"):
            self.stage = 3
        elif self.stage == 3 and in_socket("b"):
            self.stage = 4
        if self.failure is None and self.stage < 3 and (in_socket("b") or peg_touches("socket_b")):
            self.failure = "went to socket B before A"
        if self.failure is None and 1 <= self.stage < 4 and on_table and not (held["left"] or held["right"]):
            target = {2: "a", 3: "b"}.get(self.stage)  # the socket it was on its way into
            if target and at_mouth(peg_pose, target):  # let go there, not inserted (e.g. against the sleeve's rim)
                self.failure = f"let go of the peg short of socket {target.upper()}"
            else:
                self.failure = f"dropped the peg after stage {self.stage}"  # on the table and in no gripper
        return self.stage

    def reason(self) -> str | None:
        """Why the episode has not succeeded (None once stage 4 is reached)."""
        if self.stage >= N_STAGES:
            return None
        if self.failure:
            return self.failure
        return {0: "the left gripper never lifted the peg", 1: "the handover to the right gripper did not happen",
                2: "the peg never went into socket A", 3: "the peg never went into socket B after A"}[self.stage]


def socket_of_state(physics: Any, peg_pose: np.ndarray) -> str:
    """Which socket a peg placed at ``peg_pose`` (7) is in: ``a``, ``b`` or ``none`` (by the stage rule, after one
    forward pass of ``physics``; for tests and diagnosis)."""
    with physics.reset_context():
        physics.named.data.qpos["peg_joint"] = peg_pose
    pairs = touching(physics)
    for name in SOCKETS:
        if frozenset(("peg", f"pin_{name}")) in pairs or inserted(np.asarray(peg_pose, np.float64), name):
            return name
    return "none"
