"""Episode videos (MP4 through imageio's bundled ffmpeg)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: int = 20) -> Path:
    """Write (H, W, 3) uint8 frames atomically; H and W are padded to multiples of 16 for the codec."""
    path = Path(path)
    arr = np.stack([np.asarray(f, np.uint8) for f in frames])
    pad_h, pad_w = (-arr.shape[1]) % 16, (-arr.shape[2]) % 16
    if pad_h or pad_w:
        arr = np.pad(arr, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), constant_values=255)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    imageio.mimsave(tmp, list(arr), fps=fps, macro_block_size=16)
    os.replace(tmp, path)
    return path
