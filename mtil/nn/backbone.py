"""Sequence backbones with one interface: ``forward`` over a whole sequence, ``step`` for one time step.

``MambaBackbone`` is MTIL's; ``TransformerBackbone`` (causal, KV cache) and ``LSTMBackbone`` are the paper's
comparisons. ``BackboneConfig.kind`` picks one, so the ablation is a config change, not a code change.
Every backbone maps (B, L, d_model) -> (B, L, d_model) and is causal: output t depends on inputs 0..t only, which
is what lets right-padded batches train without masking inside the model.
"""

from __future__ import annotations

import warnings

import math
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtil.nn.mamba2 import Kernel, Mamba2, Mamba2State, check_input, compiled_method
from mtil.nn.norm import RMSNorm


@dataclass
class BackboneConfig:
    """Which sequence model, and its size.

    Architecture (all kinds):
        kind: ``mamba2`` (MTIL), ``transformer`` or ``lstm``.
        d_model: width of the sequence model.
        n_layers: number of residual blocks (LSTM layers for ``lstm``).
        mlp_ratio: hidden width of the per-block MLP as a multiple of d_model; 0 leaves the MLP out (Mamba-2 style).
        dropout: dropout inside the blocks.
    Mamba-2 (defaults from upstream Mamba-2):
        d_state, headdim, expand, d_conv, block_len, ngroups: see ``Mamba2``.
        chunk_size: deprecated name of ``block_len`` (older configs and checkpoints); use ``block_len``.
        kernel: ``auto`` uses mamba_ssm's Triton kernels on CUDA when importable; ``torch`` forces the PyTorch scan.
        compile: run each layer's parallel pass through ``torch.compile`` (needs a C++ compiler on a CPU; see
            ``benchmarks/bench_scan.py --compile`` for whether it pays on your machine).
    Transformer:
        n_heads: attention heads.
    """

    kind: Literal["mamba2", "transformer", "lstm"] = "mamba2"
    d_model: int = 256
    n_layers: int = 4
    mlp_ratio: float = 0.0
    dropout: float = 0.0
    d_state: int = 64
    headdim: int = 32
    expand: int = 2
    d_conv: int = 4
    block_len: int = 64
    ngroups: int = 1
    kernel: Kernel = "auto"
    n_heads: int = 4
    chunk_size: int | None = None
    compile: bool = False

    def __post_init__(self) -> None:
        if self.chunk_size is not None:
            warnings.warn("BackboneConfig: 'chunk_size' is now 'block_len' (the SSD block length; the action chunk "
                          "is the model's chunk_size); the old key still works", DeprecationWarning, stacklevel=3)
            self.block_len, self.chunk_size = self.chunk_size, None
        if self.d_model < 1 or self.n_layers < 1:
            raise ValueError(f"BackboneConfig: d_model={self.d_model} and n_layers={self.n_layers} must be >= 1")
        if self.kind == "transformer" and self.d_model % self.n_heads:
            raise ValueError(f"BackboneConfig: d_model={self.d_model} is not divisible by n_heads={self.n_heads}")

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling (checkpoints) skips ``__post_init__``: a config pickled before ``block_len`` existed has the
        block length under ``chunk_size``."""
        if "block_len" not in state and state.get("chunk_size") is not None:
            state = {**state, "block_len": state["chunk_size"], "chunk_size": None}
        self.__dict__.update({"chunk_size": None, **state})


class SequenceBackbone(nn.Module):
    """Interface shared by the backbones (and relied on by ``MTILPolicy``)."""

    d_model: int

    def init_state(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> Any:
        raise NotImplementedError

    def forward(self, x: Tensor, state: Any = None) -> tuple[Tensor, Any]:
        raise NotImplementedError

    def step(self, x: Tensor, state: Any) -> tuple[Tensor, Any]:
        raise NotImplementedError

    def outputs(self, x: Tensor) -> Tensor:
        """``forward(x)[0]`` from the zero state, where the state after the last step is not wanted (history
        windows); a backbone overrides it where skipping that state saves work."""
        return self.forward(x)[0]

    def _check_input(self, x: Tensor, rank: int, what: str) -> None:
        check_input(x, rank, self.d_model, f"{type(self).__name__}.{what}")


class MLP(nn.Module):
    def __init__(self, d_model: int, ratio: float, dropout: float) -> None:
        super().__init__()
        hidden = int(d_model * ratio)
        self.fc1, self.fc2 = nn.Linear(d_model, hidden), nn.Linear(hidden, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


# ------------------------------------------------------------------------------------------------------ Mamba-2
class MambaBackboneState(NamedTuple):
    layers: tuple[Mamba2State, ...]


class MambaBlock(nn.Module):
    """Pre-norm residual block: x + Mamba2(norm(x)), then optionally x + MLP(norm(x))."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.norm = RMSNorm(cfg.d_model)
        self.mixer = Mamba2(
            cfg.d_model, d_state=cfg.d_state, headdim=cfg.headdim, expand=cfg.expand, d_conv=cfg.d_conv,
            block_len=cfg.block_len, ngroups=cfg.ngroups, kernel=cfg.kernel, compile=cfg.compile,
        )
        self.drop = nn.Dropout(cfg.dropout)
        self.mlp = MLP(cfg.d_model, cfg.mlp_ratio, cfg.dropout) if cfg.mlp_ratio > 0 else None
        self.mlp_norm = RMSNorm(cfg.d_model) if self.mlp is not None else None

    def _mlp(self, x: Tensor) -> Tensor:
        return x if self.mlp is None else x + self.mlp(self.mlp_norm(x))

    def forward(self, x: Tensor, state: Mamba2State | None) -> tuple[Tensor, Mamba2State]:
        y, state = self.mixer(self.norm(x), state)
        return self._mlp(x + self.drop(y)), state

    def step(self, x: Tensor, state: Mamba2State) -> tuple[Tensor, Mamba2State]:
        y, state = self.mixer.step(self.norm(x), state)
        return self._mlp(x + self.drop(y)), state

    def outputs(self, x: Tensor) -> Tensor:
        return self._mlp(x + self.drop(self.mixer.outputs(self.norm(x))))


class MambaBackbone(SequenceBackbone):
    """MTIL's backbone: stacked Mamba-2 blocks whose states carry the whole trajectory history."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.d_model = cfg.d_model
        self.blocks = nn.ModuleList(MambaBlock(cfg) for _ in range(cfg.n_layers))
        self.norm_f = RMSNorm(cfg.d_model)
        self.compile = cfg.compile  # step compiled whole (norms and residuals too: per layer pays ~5x less)
        for block in self.blocks:
            block.mixer.compile_step = False
        self._compiled = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_compiled"] = None  # compiled functions belong to their process
        return state

    def init_state(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> MambaBackboneState:
        return MambaBackboneState(tuple(b.mixer.init_state(batch_size, device, dtype) for b in self.blocks))

    def _layer_states(self, state: MambaBackboneState | None) -> tuple[Mamba2State | None, ...]:
        if state is None:
            return (None,) * len(self.blocks)
        if not isinstance(state, MambaBackboneState) or len(state.layers) != len(self.blocks):
            got = len(state.layers) if isinstance(state, MambaBackboneState) else type(state).__name__
            raise ValueError(f"MambaBackbone: expected a MambaBackboneState of {len(self.blocks)} layers, got {got}")
        return state.layers

    def forward(self, x: Tensor, state: MambaBackboneState | None = None) -> tuple[Tensor, MambaBackboneState]:
        """x: (B, L, d_model) -> y: (B, L, d_model) and the state after the last step."""
        self._check_input(x, 3, "forward")
        new = []
        for block, s in zip(self.blocks, self._layer_states(state)):
            x, s = block(x, s)
            new.append(s)
        return self.norm_f(x), MambaBackboneState(tuple(new))

    def outputs(self, x: Tensor) -> Tensor:
        self._check_input(x, 3, "outputs")
        for block in self.blocks:
            x = block.outputs(x)
        return self.norm_f(x)

    def step(self, x: Tensor, state: MambaBackboneState) -> tuple[Tensor, MambaBackboneState]:
        """x: (B, d_model) -> y: (B, d_model) and the new state."""
        self._check_input(x, 2, "step")
        if getattr(self, "compile", False) and not (x.is_cuda and self.blocks[0].mixer._use_fused(x)):
            return compiled_method(self, "_step", x)(x, state)
        return self._step(x, state)

    def _step(self, x: Tensor, state: MambaBackboneState) -> tuple[Tensor, MambaBackboneState]:
        new = []
        for block, s in zip(self.blocks, self._layer_states(state)):
            x, s = block.step(x, s)
            new.append(s)
        return self.norm_f(x), MambaBackboneState(tuple(new))


# -------------------------------------------------------------------------------------------------- Transformer
class KVCache(NamedTuple):
    keys: tuple[Tensor, ...]  # per layer (B, n_heads, T, head_dim)
    values: tuple[Tensor, ...]


def sinusoidal_positions(positions: Tensor, dim: int) -> Tensor:
    """(T,) integer positions -> (T, dim) sinusoidal encodings (Vaswani et al. 2017); no length limit."""
    freqs = torch.exp(torch.arange(0, dim, 2, device=positions.device, dtype=torch.float32) * (-math.log(10000.0) / dim))
    angles = positions.float()[:, None] * freqs[None]  # (T, dim/2)
    return torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)[:, :dim]


class TransformerBlock(nn.Module):
    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.n_heads, self.dropout = cfg.n_heads, cfg.dropout
        self.norm1, self.norm2 = RMSNorm(cfg.d_model), RMSNorm(cfg.d_model)
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.mlp = MLP(cfg.d_model, cfg.mlp_ratio if cfg.mlp_ratio > 0 else 4.0, cfg.dropout)

    def forward(self, x: Tensor, past_k: Tensor, past_v: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        bsz, seqlen, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(bsz, seqlen, 3, self.n_heads, d // self.n_heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, nh, L, hd)
        k, v = torch.cat([past_k, k], dim=2), torch.cat([past_v, v], dim=2)  # (B, nh, P+L, hd)
        past = past_k.size(2)
        # query i (absolute position past+i) sees keys 0..past+i
        mask = torch.ones(seqlen, past + seqlen, dtype=torch.bool, device=x.device).tril(diagonal=past)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        x = x + self.proj(y.transpose(1, 2).reshape(bsz, seqlen, d))
        return x + self.mlp(self.norm2(x)), k, v


class TransformerBackbone(SequenceBackbone):
    """Causal Transformer over the whole history; ``step`` appends to a KV cache (cost grows with t)."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.d_model, self.n_heads = cfg.d_model, cfg.n_heads
        self.blocks = nn.ModuleList(TransformerBlock(cfg) for _ in range(cfg.n_layers))
        self.norm_f = RMSNorm(cfg.d_model)

    def init_state(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> KVCache:
        p = self.norm_f.weight
        empty = torch.zeros(batch_size, self.n_heads, 0, self.d_model // self.n_heads, device=device or p.device, dtype=dtype or p.dtype)
        return KVCache((empty,) * len(self.blocks), (empty,) * len(self.blocks))

    def forward(self, x: Tensor, state: KVCache | None = None) -> tuple[Tensor, KVCache]:
        """x: (B, L, d_model) -> y: (B, L, d_model) and the cache extended by L positions."""
        self._check_input(x, 3, "forward")
        if state is None:
            state = self.init_state(x.size(0), x.device, x.dtype)
        if not isinstance(state, KVCache) or len(state.keys) != len(self.blocks) or state.keys[0].size(0) != x.size(0):
            raise ValueError(f"TransformerBackbone: state is not a KVCache of {len(self.blocks)} layers for batch {x.size(0)}")
        past = state.keys[0].size(2)
        x = x + sinusoidal_positions(torch.arange(past, past + x.size(1), device=x.device), self.d_model).to(x.dtype)
        keys, values = [], []
        for block, pk, pv in zip(self.blocks, state.keys, state.values):
            x, k, v = block(x, pk, pv)
            keys.append(k)
            values.append(v)
        return self.norm_f(x), KVCache(tuple(keys), tuple(values))

    def step(self, x: Tensor, state: KVCache) -> tuple[Tensor, KVCache]:
        self._check_input(x, 2, "step")
        y, state = self.forward(x[:, None], state)
        return y[:, 0], state


# --------------------------------------------------------------------------------------------------------- LSTM
class LSTMState(NamedTuple):
    h: Tensor  # (n_layers, B, d_model)
    c: Tensor


class LSTMBackbone(SequenceBackbone):
    """Stacked LSTM: the recurrent baseline with the same history access as MTIL."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.d_model, self.n_layers = cfg.d_model, cfg.n_layers
        self.lstm = nn.LSTM(cfg.d_model, cfg.d_model, cfg.n_layers, batch_first=True, dropout=cfg.dropout if cfg.n_layers > 1 else 0.0)
        self.norm_f = RMSNorm(cfg.d_model)

    def init_state(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> LSTMState:
        p = self.norm_f.weight
        zeros = torch.zeros(self.n_layers, batch_size, self.d_model, device=device or p.device, dtype=dtype or p.dtype)
        return LSTMState(zeros, zeros.clone())

    def forward(self, x: Tensor, state: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        self._check_input(x, 3, "forward")
        if state is None:
            state = self.init_state(x.size(0), x.device, x.dtype)
        want = (self.n_layers, x.size(0), self.d_model)
        if not isinstance(state, LSTMState) or tuple(state.h.shape) != want:
            got = tuple(state.h.shape) if isinstance(state, LSTMState) else type(state).__name__
            raise ValueError(f"LSTMBackbone: expected an LSTMState with h of shape {want}, got {got}")
        y, (h, c) = self.lstm(x, (state.h, state.c))
        return self.norm_f(y), LSTMState(h, c)

    def step(self, x: Tensor, state: LSTMState) -> tuple[Tensor, LSTMState]:
        self._check_input(x, 2, "step")
        y, state = self.forward(x[:, None], state)
        return y[:, 0], state


def build_backbone(cfg: BackboneConfig) -> SequenceBackbone:
    kinds = {"mamba2": MambaBackbone, "transformer": TransformerBackbone, "lstm": LSTMBackbone}
    if cfg.kind not in kinds:
        raise ValueError(f"BackboneConfig.kind must be one of {sorted(kinds)}, got {cfg.kind!r}")
    return kinds[cfg.kind](cfg)
