"""Limited-history wrapper: the paper's "k-step history" ablation (k = 1 is a Markovian policy).

The output at t is the backbone run from its zero state over the encodings t-k+1..t only. Before the first k steps
the window is filled by repeating the first encoding (frame-stacking convention, as in robomimic), both in
training and in ``step``, so the two paths agree exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from mtil.nn.backbone import SequenceBackbone


class WindowState(NamedTuple):
    recent: Tensor  # (B, n, d_model): the last n <= k-1 encodings; n = 0 before the first step


class WindowedBackbone(SequenceBackbone):
    def __init__(self, backbone: SequenceBackbone, window: int) -> None:
        super().__init__()
        if window < 1:
            raise ValueError(f"WindowedBackbone: window must be >= 1, got {window}")
        self.backbone, self.window, self.d_model = backbone, window, backbone.d_model

    def init_state(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> WindowState:
        p = next(self.backbone.parameters())
        return WindowState(torch.zeros(batch_size, 0, self.d_model, device=device or p.device, dtype=dtype or p.dtype))

    def forward(self, x: Tensor, state: WindowState | None = None, steps: Tensor | None = None) -> tuple[Tensor, WindowState]:
        """x: (B, L, d_model) -> y: (B, L, d_model), each y[:, t] computed from its own window only; with
        ``steps`` (B, S), y: (B, S, d_model) at those steps, and only their windows run."""
        self._check_input(x, 3, "forward")
        bsz, seqlen, d = x.shape
        k = self.window
        if state is None:
            state = self.init_state(bsz, x.device, x.dtype)
        if not isinstance(state, WindowState) or state.recent.size(0) != bsz or state.recent.size(-1) != d:
            raise ValueError(f"WindowedBackbone: expected a WindowState for batch {bsz} and d_model {d}")
        recent = state.recent
        if recent.size(1) == 0:  # fresh trajectory: repeat the first encoding
            recent = x[:, :1].expand(bsz, k - 1, d)
        seq = torch.cat([recent.to(x.dtype), x], dim=1)  # (B, k-1+L, d)
        windows = seq.unfold(1, k, 1)  # (B, L, d, k): the window ending at each step
        if steps is not None:
            windows = at_steps(windows, steps)  # (B, S, d, k)
        n = windows.size(1)
        y = self.backbone.outputs(windows.permute(0, 1, 3, 2).reshape(bsz * n, k, d))[:, -1].view(bsz, n, d)
        return y, WindowState(seq[:, seq.size(1) - (k - 1):])

    def step(self, x: Tensor, state: WindowState) -> tuple[Tensor, WindowState]:
        self._check_input(x, 2, "step")
        y, state = self.forward(x[:, None], state)
        return y[:, 0], state


def at_steps(x: Tensor, steps: Tensor) -> Tensor:
    """x: (B, L, ...) -> (B, S, ...) at ``steps`` (B, S), each row its own steps."""
    return x[torch.arange(x.size(0), device=x.device)[:, None], steps]


def parse_history(history: str) -> int | None:
    """``"full"`` -> None (unbounded); ``"window=k"`` -> k."""
    h = history.strip().lower()
    if h == "full":
        return None
    if h.startswith("window="):
        try:
            k = int(h.split("=", 1)[1])
        except ValueError:
            k = 0
        if k >= 1:
            return k
    raise ValueError(f"history must be 'full' or 'window=k' with k >= 1, got {history!r}")
