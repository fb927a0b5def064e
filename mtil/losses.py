"""Chunk targets and the masked chunk loss over right-padded whole-trajectory batches."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

ChunkPadding = Literal["repeat_last", "mask"]


def chunk_targets(actions: Tensor, lengths: Tensor, chunk_size: int, padding: ChunkPadding = "repeat_last") -> tuple[Tensor, Tensor]:
    """Targets a_{t:t+K-1} for every step of every trajectory.

    Past the end of a trajectory the chunk either repeats the last action (``repeat_last``, the MTIL paper's
    choice) or those entries are masked out (``mask``, ACT's ``is_pad``).

    Args:
        actions: (B, L, A) right-padded actions; lengths: (B,) valid steps per trajectory.

    Returns:
        targets: (B, L, K, A); valid: (B, L, K) bool, False on padded steps and (for ``mask``) past the end.
    """
    bsz, seqlen, _ = actions.shape
    steps = torch.arange(seqlen, device=actions.device)
    t = steps[:, None] + torch.arange(chunk_size, device=actions.device)[None]  # (L, K)
    last = (lengths.to(actions.device) - 1).clamp(min=0)[:, None, None]  # (B, 1, 1)
    idx = torch.minimum(t[None], last)  # (B, L, K)
    targets = torch.gather(actions, 1, idx.reshape(bsz, -1, 1).expand(-1, -1, actions.size(-1)))
    targets = targets.view(bsz, seqlen, chunk_size, -1)
    valid = (steps[None] < lengths.to(actions.device)[:, None])[..., None].expand(-1, -1, chunk_size)  # (B, L, K)
    if padding == "mask":
        valid = valid & (t[None] <= last)
    elif padding != "repeat_last":
        raise ValueError(f"chunk padding must be 'repeat_last' or 'mask', got {padding!r}")
    return targets, valid


def masked_chunk_loss(pred: Tensor, targets: Tensor, valid: Tensor, kind: Literal["mse", "l1"] = "mse") -> tuple[Tensor, Tensor]:
    """Mean error over valid (step, chunk offset) pairs, each averaged over the action dims.

    Padding contributes nothing to the sum or the count, so a padded batch gives the same loss (and gradients)
    as its trajectories concatenated. Returns (loss, number of valid pairs).
    """
    diff = pred - targets
    err = diff.square() if kind == "mse" else diff.abs() if kind == "l1" else None
    if err is None:
        raise ValueError(f"loss must be 'mse' or 'l1', got {kind!r}")
    count = valid.sum()
    loss = (err.mean(-1) * valid).sum() / count.clamp(min=1)
    return loss, count


def sample_steps(mask: Tensor, count: int) -> Tensor:
    """(B, S) distinct steps of each trajectory, in order, drawn uniformly among its real steps (``mask`` (B, L)
    True there); S = min(count, L). A trajectory with fewer than S real steps gets all of them and then padded
    steps, which the loss's valid mask drops."""
    keys = torch.rand(mask.shape, device=mask.device).masked_fill(~mask.bool(), -1.0)
    return keys.topk(min(count, mask.size(1)), dim=1).indices.sort(dim=1).values
