"""The common batch: B whole trajectories right-padded to the longest, with a mask of valid steps.

    batch[OBS][key]  (B, L, *shape)   observations; images (B, L, 3, H, W) uint8
    batch[ACTION]    (B, L, A)        float32
    batch[MASK]      (B, L)           bool, True on valid steps
    batch[LENGTH]    (B,)             int64
    batch[INDEX]     (B,)             int64, trajectory index in its dataset (for tracing and DDP checks)

Padded steps hold zeros; the models are causal, so they never influence valid steps, and the loss masks them.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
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


def _padded_like(ref: Tensor, shape: tuple[int, ...]) -> Tensor:
    """An uninitialised tensor for a padded batch; in a data-loader worker it is allocated in shared memory, as
    torch's default collate does, so handing the batch to the main process copies nothing (for a batch of image
    trajectories that copy would double the worker's memory: 2.9 GB for 8 x 400 frames at 480x640)."""
    if torch.utils.data.get_worker_info() is None or ref.device.type != "cpu":
        return ref.new_empty(shape)
    n = int(np.prod(shape)) if shape else 1
    storage = torch.UntypedStorage._new_shared(n * ref.element_size())
    return ref.new_empty(0).set_(storage, 0, shape, torch.empty(shape, device="meta").stride())


def pad_trajectories(items: Iterable[Mapping[str, Any]], lengths: Sequence[int] | None = None) -> dict[str, Any]:
    """Collate trajectories ``{OBS: {key: (T, ...)}, ACTION: (T, A), INDEX: int}`` into one padded batch.

    With ``lengths`` (each item's T, known beforehand, e.g. from file metadata) ``items`` may be a generator: the
    batch is allocated from the first item and every item is copied in and released before the next is read,
    so a worker never holds the batch's trajectories and their padded copy at once."""
    if lengths is None:
        items = list(items)
        lengths = [len(it[ACTION]) for it in items]
    lens = torch.tensor(list(lengths), dtype=torch.long)
    if not len(lens):
        raise ValueError("pad_trajectories: empty batch")
    if (lens < 1).any():
        raise ValueError(f"pad_trajectories: empty trajectory in batch (lengths {lens.tolist()})")
    seqlen, n = int(lens.max()), len(lens)
    out: dict[str, Tensor] = {}
    index = torch.full((n,), -1, dtype=torch.long)
    keys: list[str] = []
    i = -1
    for i, item in enumerate(items):
        if i >= n:
            raise ValueError(f"pad_trajectories: more items than the {n} lengths given")
        arrays = {**{f"{OBS}/{k}": _as_tensor(item[OBS][k]) for k in item[OBS]}, ACTION: _as_tensor(item[ACTION])}
        if not out:
            keys = list(item[OBS])
            out = {k: _padded_like(t, (n, seqlen, *t.shape[1:])) for k, t in arrays.items()}
        for k, t in arrays.items():
            if len(t) != lens[i]:
                raise ValueError(f"pad_trajectories: item {i} ({k}) has {len(t)} steps, its length says {int(lens[i])}")
            out[k][i, : len(t)] = t
            out[k][i, len(t):] = 0
        index[i] = int(item.get(INDEX, -1))
        del item, arrays
    if i + 1 != n:
        raise ValueError(f"pad_trajectories: {i + 1} items for {n} lengths")
    return {
        OBS: {k: out[f"{OBS}/{k}"] for k in keys},
        ACTION: out[ACTION].float(),
        MASK: torch.arange(seqlen)[None] < lens[:, None],
        LENGTH: lens,
        INDEX: index,
    }


# ------------------------------------------------------------------------------------------------ windows
# The Markovian baselines (ACT, Diffusion Policy) train on windows sampled from trajectories, not on whole
# trajectories. A window batch uses the same keys, with these shapes (n_obs = obs_steps, H = action_steps):
#
#     batch[OBS][key]       (B, n_obs, *shape)  observations t-n_obs+1..t (before step 0: the first one repeated)
#     batch[ACTION]         (B, H, A)           actions t+action_start .. t+action_start+H-1, clamped to the trajectory
#     batch[ACTION_VALID]   (B, H)              True where that action exists (False: a repeated edge action)
#     batch[MASK]           (B, n_obs)          all True (every observation step holds a real frame)
#     batch[LENGTH]         (B,)                n_obs
#     batch[INDEX]          (B,)                window index in its dataset (unique: what the data audit counts)
#     batch[TRAJECTORY]     (B,)                trajectory index;  batch[STEP] (B,): t
ACTION_VALID = "action_valid"
TRAJECTORY = "trajectory"
STEP = "step"


@dataclass(frozen=True)
class WindowSpec:
    """What a window-trained policy sees of a trajectory around step t.

    Args:
        obs_steps: observations t-obs_steps+1..t (Diffusion Policy: 2; ACT: 1).
        action_start: offset of the first action target from t (ACT: 0, its chunk a_{t:t+K}; Diffusion Policy:
            -(obs_steps-1), its horizon starts at the oldest observation).
        action_steps: number of action targets (ACT: K = 100; Diffusion Policy: the horizon, 16).
        pad_after: how many action targets may lie past the trajectory's end (repeated last action); None: any,
            every step t is a window (ACT samples every start step); Diffusion Policy: n_action_steps - 1.
        batch_size: windows per batch (ACT: 8; Diffusion Policy: 256 low-dim, 64 images).
    """

    obs_steps: int = 1
    action_start: int = 0
    action_steps: int = 1
    pad_after: int | None = None
    batch_size: int = 64

    def __post_init__(self) -> None:
        if self.obs_steps < 1 or self.action_steps < 1 or self.batch_size < 1:
            raise ValueError(f"WindowSpec: obs_steps, action_steps and batch_size must be >= 1, got {self}")
        if self.pad_after is not None and self.pad_after < 0:
            raise ValueError(f"WindowSpec: pad_after must be >= 0 or None, got {self.pad_after}")

    def steps(self, length: int) -> range:
        """The window steps t of a trajectory of ``length`` steps (at least its first step)."""
        if self.pad_after is None:
            return range(length)
        last = length + self.pad_after - self.action_start - self.action_steps
        return range(max(min(last, length - 1), 0) + 1)

    def indices(self, length: int, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs steps, action steps, action valid) of the window at t, indices clamped to 0..length-1."""
        obs = np.clip(np.arange(t - self.obs_steps + 1, t + 1), 0, length - 1)
        raw = np.arange(t + self.action_start, t + self.action_start + self.action_steps)
        return obs, np.clip(raw, 0, length - 1), (raw >= 0) & (raw < length)


def collate_windows(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack window items ``{OBS: {key: (n_obs, ...)}, ACTION: (H, A), ACTION_VALID: (H,), INDEX, TRAJECTORY,
    STEP}`` into a window batch (all windows of a spec have the same shapes: no padding)."""
    if not items:
        raise ValueError("collate_windows: empty batch")
    n_obs = len(next(iter(items[0][OBS].values())))
    return {
        OBS: {k: torch.stack([_as_tensor(it[OBS][k]) for it in items]) for k in items[0][OBS]},
        ACTION: torch.stack([_as_tensor(it[ACTION]) for it in items]).float(),
        ACTION_VALID: torch.stack([_as_tensor(it[ACTION_VALID]) for it in items]),
        MASK: torch.ones(len(items), n_obs, dtype=torch.bool),
        LENGTH: torch.full((len(items),), n_obs, dtype=torch.long),
        INDEX: torch.tensor([int(it[INDEX]) for it in items], dtype=torch.long),
        TRAJECTORY: torch.tensor([int(it[TRAJECTORY]) for it in items], dtype=torch.long),
        STEP: torch.tensor([int(it[STEP]) for it in items], dtype=torch.long),
    }


def check_observations(obs_spec: Mapping[str, Sequence[int]], obs: Mapping[str, Tensor], lead_dims: int, who: str,
                       specs: Mapping[str, Sequence[int]] | None = None) -> None:
    """Every key of ``obs_spec`` present in ``obs`` with shape (*lead, *spec), all keys sharing the same ``lead_dims``
    leading dims; ``specs`` replaces a key's trailing shape (e.g. a cached camera's feature vector). Raises a
    ``ValueError`` starting with ``who`` that names the key and both shapes."""
    missing = sorted(set(obs_spec) - set(obs))
    if missing:
        raise ValueError(f"{who}: observation keys {missing} missing; got {sorted(obs)}")
    lead = None
    for k, spec in obs_spec.items():
        spec = tuple((specs or {}).get(k, spec))
        shape = tuple(obs[k].shape)
        if len(shape) != lead_dims + len(spec) or shape[lead_dims:] != spec or (lead is not None and shape[:lead_dims] != lead):
            dims = {1: "(B, ", 2: "(B, L, "}.get(lead_dims, f"({lead_dims} leading dims, ")
            raise ValueError(f"{who}: observation {k!r} should have shape {dims}{', '.join(map(str, spec))})"
                             f"{'' if lead is None else ' with leading dims ' + str(lead)}, got {shape}")
        lead = shape[:lead_dims]
