"""``TrajectoryAudit``: which trajectories each rank trained on, checked for overlap across ranks.

Scaling out is where data silently goes wrong (every rank reading the same shards, a sampler not split by
rank). Each epoch this gathers the batch ``index`` of every rank and logs on rank 0 the number of
trajectories trained on (``data/trajectories``) and of those seen more than once (``data/duplicates``; 0 is
right), plus ``data_audit/epoch_NNN.json`` with each rank's list.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import lightning as L
import torch

from mtil.tracking import logger_step, mlflow_logger
from mtil.batch import INDEX


class TrajectoryAudit(L.Callback):
    def __init__(self, log_lists: bool = True) -> None:
        self.log_lists = log_lists
        self.seen: list[int] = []

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.seen = []

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        self.seen += batch[INDEX].tolist()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        mine = torch.tensor(self.seen, dtype=torch.long, device=pl_module.device)
        counts = trainer.strategy.all_gather(torch.tensor([len(mine)], device=pl_module.device)).reshape(-1)
        longest = int(counts.max())
        padded = torch.full((longest,), -1, dtype=torch.long, device=pl_module.device)
        padded[: len(mine)] = mine
        every = trainer.strategy.all_gather(padded).reshape(-1, longest).cpu()
        per_rank = [every[r, : int(counts[r])].tolist() for r in range(every.shape[0])]
        if not trainer.is_global_zero:
            return
        total = Counter(i for ids in per_rank for i in ids)
        metrics = {"data/trajectories": float(sum(total.values())), "data/duplicates": float(sum(c - 1 for c in total.values()))}
        for lg in trainer.loggers:
            lg.log_metrics(metrics, step=logger_step(trainer))
        logger = mlflow_logger(trainer)
        if self.log_lists and logger is not None:
            logger.experiment.log_dict(logger.run_id, {"epoch": trainer.current_epoch, "ranks": per_rank},
                                       f"data_audit/epoch_{trainer.current_epoch:03d}.json")
