"""Simulated environments: ALOHA (ACT's tasks and the paper's sequential insertion), robosuite (Robomimic),
LIBERO, the memory tasks, and rollouts in worker processes."""

from __future__ import annotations

import importlib.util
import os
import sys


def headless_rendering() -> None:
    """Headless MuJoCo rendering through EGL unless the user chose another backend (MuJoCo reads ``MUJOCO_GL``
    when it is first imported: call this at the top of a module that may import it)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def load_triton_before_egl() -> None:
    """Triton, which torch imports on an optimiser's first step or in ``torch.compile``, crashes the process
    (segmentation fault) when it is loaded after an EGL context exists, as its LLVM meets Mesa's: environments
    call this before they open one (only then, as the import takes seconds)."""
    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401
