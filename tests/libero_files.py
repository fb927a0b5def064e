"""Small files in LIBERO's layout with random contents (LIBERO's own data cannot be downloaded here)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np


def write_libero_file(path: str | Path, task: str, demos: int = 3, steps: tuple[int, int] = (20, 30), image_size: int = 128,
                      suite: str = "libero_10", language: str | None = None, seed: int = 0) -> Path:
    """A small file in LIBERO's layout with random contents (tests, and trying the loader without the data)."""
    rng = np.random.default_rng(seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        bddl = f"chiliocosm/bddl_files/{suite}/{task}.bddl"
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen_tabletop_manipulation", "domain_name": "robosuite",
                                                 "language_instruction": language or task.replace("_", " ").lower()})
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation", "bddl_file": bddl,
                                             "env_kwargs": {"bddl_file_name": bddl, "camera_heights": image_size}})
        data.attrs["bddl_file_name"] = bddl
        data.attrs["macros_image_convention"] = "opengl"
        total = 0
        for d in range(demos):
            n = int(rng.integers(steps[0], steps[1] + 1))
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = n
            g.attrs["init_state"] = rng.normal(size=9)
            img = np.zeros((n, image_size, image_size, 3), np.uint8)
            img[:, : image_size // 4] = 255  # a white band at the top of the stored (upside-down) image
            g.create_dataset("obs/agentview_rgb", data=img)
            g.create_dataset("obs/eye_in_hand_rgb", data=rng.integers(0, 255, (n, image_size, image_size, 3), dtype=np.uint8))
            g.create_dataset("obs/joint_states", data=rng.normal(size=(n, 7)))
            g.create_dataset("obs/gripper_states", data=rng.normal(size=(n, 2)))
            g.create_dataset("obs/ee_states", data=rng.normal(size=(n, 6)))
            g.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)))
            g.create_dataset("states", data=rng.normal(size=(n, 9)))
            g.create_dataset("rewards", data=np.zeros(n))
            dones = np.zeros(n, np.uint8)
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
            total += n
        data.attrs["num_demos"] = demos
        data.attrs["total"] = total
    os.replace(tmp, path)
    return path
