"""Episode videos: MP4 through imageio's bundled ffmpeg, or a GIF written in-process when ffmpeg cannot start.

ffmpeg runs as a child process; forking a large training process can fail with ENOMEM under the kernel's
heuristic overcommit, so the GIF fallback (Pillow, no child process) keeps the rollout visible in MLflow.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: int = 20, min_side: int = 256) -> Path:
    """Write (H, W, 3) uint8 frames atomically and return the file written: ``path`` (MP4; H and W padded to
    multiples of 16 for the codec), or the same name with ``.gif`` when ffmpeg cannot be started. Frames whose
    short side is under ``min_side`` are enlarged by a whole factor (nearest pixel), so a 96-px render is not a
    stamp in MLflow's player."""
    path = Path(path)
    arr = np.stack([np.asarray(f, np.uint8) for f in frames])
    k = -(-min_side // min(arr.shape[1:3]))  # ceil
    if k > 1:
        arr = arr.repeat(k, axis=1).repeat(k, axis=2)
    pad_h, pad_w = (-arr.shape[1]) % 16, (-arr.shape[2]) % 16
    padded = np.pad(arr, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), constant_values=255) if pad_h or pad_w else arr
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        imageio.mimsave(tmp, list(padded), fps=fps, macro_block_size=16)
    except OSError:
        tmp.unlink(missing_ok=True)
        path = path.with_suffix(".gif")
        tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.gif")
        imageio.mimsave(tmp, list(arr), format="GIF", duration=1000 / fps, loop=0)
    os.replace(tmp, path)
    return path
