"""The ``lifelong:`` section of a config (a group of the CLI's parser, so every verb validates it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

@dataclass
class LifelongConfig:
    """The ``lifelong:`` section of a config.

    Args:
        strategy: ``ewc`` or ``sequential`` (plain fine-tuning, LIBERO's SeqL baseline).
        ewc_strength: λ of the EWC penalty; ewc_gamma: decay of older tasks' Fisher (online EWC).
        fisher_batches: training batches the Fisher is estimated on.
        tasks: task indices in training order (default: all, in the data module's order).
        eval_every: epochs between success evaluations of the current task (from epoch 0 on).
        episodes: rollouts per evaluation (LIBERO: 20).
        num_workers: rollout worker processes.
        seed: seed of the evaluation episodes.
        output: also write the results (matrix, curves, metrics) as JSON here.
    """

    strategy: Literal["ewc", "sequential"] = "ewc"
    ewc_strength: float = 5e4
    ewc_gamma: float = 0.9
    fisher_batches: int = 8
    tasks: list[int] | None = None
    eval_every: int = 5
    episodes: int = 20
    num_workers: int = 0
    seed: int = 0
    output: str | None = None
