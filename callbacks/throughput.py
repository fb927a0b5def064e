"""``TrajectoryThroughput``: Lightning's ThroughputMonitor counting trajectories (samples) and valid steps (items).

Logs ``train/device/samples_per_sec`` (trajectories), ``train/device/items_per_sec`` (valid, unpadded steps) and
(for several ranks) their all-rank totals ``train/samples_per_sec``, ``train/items_per_sec``; add it with
``--trainer.callbacks+=callbacks.throughput.TrajectoryThroughput``.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch.callbacks import ThroughputMonitor

from mtil.batch import LENGTH, MASK


def trajectories(batch: Any) -> int:
    return int(batch[LENGTH].numel())


def valid_steps(batch: Any) -> int:
    return int(batch[MASK].sum())


class TrajectoryThroughput(ThroughputMonitor):
    def __init__(self, window_size: int = 100) -> None:
        super().__init__(batch_size_fn=trajectories, length_fn=valid_steps, window_size=window_size)
