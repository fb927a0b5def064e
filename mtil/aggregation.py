"""Turning overlapping action chunks into one action per control step.

``temporal``: ACT's temporal ensembling (Zhao et al. 2023, §3.3). At step t every chunk predicted at t' in
(t-K, t] has an action for t; they are averaged with weights w_i = exp(-m * i), i = 0 the oldest prediction,
so a small m (0.01, ACT's value) weighs old and new almost equally and a larger m favours the oldest.
``chunk``: open-loop chunk execution, a new query every ``query_every`` steps.
"""

from __future__ import annotations

from collections import deque
from typing import Literal

import torch
from torch import Tensor


class ActionAggregator:
    def __init__(self, chunk_size: int, mode: Literal["temporal", "chunk"] = "temporal", m: float = 0.01, query_every: int | None = None) -> None:
        if mode not in ("temporal", "chunk"):
            raise ValueError(f"ActionAggregator: mode must be 'temporal' or 'chunk', got {mode!r}")
        self.chunk_size, self.mode, self.m = chunk_size, mode, m
        self.query_every = chunk_size if query_every is None else query_every
        if not 1 <= self.query_every <= chunk_size:
            raise ValueError(f"ActionAggregator: query_every={self.query_every} must be in [1, chunk_size={chunk_size}]")
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self._chunks: deque[tuple[int, Tensor]] = deque()  # (time predicted, (B, K, A)), oldest first

    def needs_query(self) -> bool:
        """Whether the policy must be queried for a new chunk at the current step."""
        return self.mode == "temporal" or self.t % self.query_every == 0

    def __call__(self, chunk: Tensor | None) -> Tensor:
        """Give the chunk predicted at this step (None when ``needs_query()`` was False); returns (B, A)."""
        if chunk is not None:
            if chunk.ndim != 3 or chunk.size(1) != self.chunk_size:
                raise ValueError(f"ActionAggregator: expected a chunk (B, K={self.chunk_size}, A), got {tuple(chunk.shape)}")
            if self.mode == "chunk":
                self._chunks.clear()
            self._chunks.append((self.t, chunk))
        elif self.needs_query():
            raise ValueError(f"ActionAggregator: step {self.t} needs a new chunk, got None")
        while self._chunks and self._chunks[0][0] <= self.t - self.chunk_size:
            self._chunks.popleft()
        if self.mode == "chunk":
            t0, c = self._chunks[-1]
            action = c[:, self.t - t0]
        else:
            preds = torch.stack([c[:, self.t - t0] for t0, c in self._chunks])  # (n, B, A), oldest first
            w = torch.exp(-self.m * torch.arange(len(preds), dtype=preds.dtype, device=preds.device))
            action = (w[:, None, None] * preds).sum(0) / w.sum()
        self.t += 1
        return action
