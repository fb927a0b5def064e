"""The common batch: B whole trajectories right-padded to the longest, with a mask of valid steps.

    batch[OBS][key]  (B, L, *shape)   observations; images (B, L, 3, H, W) uint8
    batch[ACTION]    (B, L, A)        float32
    batch[MASK]      (B, L)           bool, True on valid steps
    batch[LENGTH]    (B,)             int64
    batch[INDEX]     (B,)             int64, trajectory index in its dataset (for tracing and DDP checks)

Padded steps hold zeros; the models are causal, so they never influence valid steps, and the loss masks them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

OBS = "obs"
ACTION = "action"
MASK = "mask"
LENGTH = "length"
INDEX = "index"


def _as_tensor(x: Any) -> Tensor:
    return x if isinstance(x, Tensor) else torch.from_numpy(np.ascontiguousarray(x))


def pad_trajectories(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Collate trajectories ``{OBS: {key: (T, ...)}, ACTION: (T, A), INDEX: int}`` into one padded batch."""
    if not items:
        raise ValueError("pad_trajectories: empty batch")
    lengths = torch.tensor([len(it[ACTION]) for it in items], dtype=torch.long)
    if (lengths < 1).any():
        raise ValueError(f"pad_trajectories: empty trajectory in batch (lengths {lengths.tolist()})")
    seqlen = int(lengths.max())

    def pad(arrays: Sequence[Any]) -> Tensor:
        ts = [_as_tensor(a) for a in arrays]
        out = ts[0].new_zeros((len(ts), seqlen, *ts[0].shape[1:]))
        for i, t in enumerate(ts):
            out[i, : len(t)] = t
        return out

    keys = list(items[0][OBS])
    return {
        OBS: {k: pad([it[OBS][k] for it in items]) for k in keys},
        ACTION: pad([it[ACTION] for it in items]).float(),
        MASK: torch.arange(seqlen)[None] < lengths[:, None],
        LENGTH: lengths,
        INDEX: torch.tensor([int(it.get(INDEX, -1)) for it in items], dtype=torch.long),
    }
