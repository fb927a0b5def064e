"""The Mamba-2 layer (Dao & Gu 2024) with a parallel ``forward`` for training and an O(1) ``step`` for control.

Layout follows the published design: one input projection split into (z, xBC, dt); a depthwise causal conv over
xBC and SiLU; dt = softplus(dt + dt_bias); A = -exp(A_log) per head; a D skip; a gated RMSNorm; an output
projection. The SSD scan is ``mtil.nn.ssd`` (pure PyTorch); on CUDA tensors the Triton kernels of the optional
``mamba_ssm`` package are used instead when importable, through their autograd-capable entry points only.
"""

from __future__ import annotations

import math
import os
import shutil
import warnings
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtil.nn.norm import GatedRMSNorm
from mtil.nn.ssd import ssd_chunked, ssd_step

try:  # optional fused kernels; never required
    from mamba_ssm.ops.triton.selective_state_update import selective_state_update
    from mamba_ssm.ops.triton.ssd_combined import mamba_chunk_scan_combined

    HAS_MAMBA_SSM = True
except ImportError:  # pragma: no cover - depends on the environment
    HAS_MAMBA_SSM = False

Kernel = Literal["auto", "torch", "mamba_ssm"]


def check_input(x: Tensor, rank: int, d_model: int, where: str) -> None:
    """Raise a ValueError naming the expected and actual shapes unless x is (B, L, d_model) / (B, d_model)."""
    if x.ndim != rank or x.size(-1) != d_model:
        expected = "(B, L, d_model)" if rank == 3 else "(B, d_model)"
        raise ValueError(f"{where}: expected x of shape {expected} with d_model={d_model}, got {tuple(x.shape)}")


def compiled_method(module: nn.Module, name: str, x: Tensor):
    """``torch.compile`` of ``module.<name>``, built on first use and kept on the module (not pickled with it:
    see ``Mamba2.__getstate__``); refused with what to do where inductor cannot build kernels."""
    compiled = module.__dict__.get("_compiled") or {}
    if name not in compiled:
        if x.device.type == "cpu" and not any(shutil.which(c) for c in (os.environ.get("CXX", ""), "c++", "g++", "clang++") if c):
            raise RuntimeError(f"{type(module).__name__}: compile: true needs a C++ compiler on a CPU (torch.compile's "
                               "inductor builds C++ kernels); install one (apt-get install g++) or set compile: false")
        compiled[name] = torch.compile(getattr(module, name), dynamic=False)
        module.__dict__["_compiled"] = compiled
    return compiled[name]


class Mamba2State(NamedTuple):
    """Recurrent state of one layer: the conv window and the SSM state."""

    conv: Tensor  # (B, conv_dim, d_conv - 1): the last d_conv - 1 inputs of the causal conv
    ssm: Tensor  # (B, H, P, N), always fp32


class Mamba2(nn.Module):
    def __init__(
        self,
        d_model: int,
        d_state: int = 64,
        headdim: int = 32,
        expand: int = 2,
        d_conv: int = 4,
        block_len: int = 64,
        ngroups: int = 1,
        dt_min: float = 0.001,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        a_init_range: tuple[float, float] = (1.0, 16.0),
        bias: bool = False,
        conv_bias: bool = True,
        kernel: Kernel = "auto",
        chunk_size: int | None = None,
        compile: bool = False,
    ) -> None:
        super().__init__()
        if chunk_size is not None:
            warnings.warn("Mamba2: 'chunk_size' is now 'block_len'", DeprecationWarning, stacklevel=2)
            block_len = chunk_size
        d_inner = expand * d_model
        if d_inner % headdim:
            raise ValueError(
                f"Mamba2: d_model * expand = {d_model} * {expand} = {d_inner} is not divisible by headdim={headdim}"
            )
        nheads = d_inner // headdim
        if nheads % ngroups:
            raise ValueError(f"Mamba2: nheads={nheads} is not divisible by ngroups={ngroups}")
        if d_conv < 1 or block_len < 1:
            raise ValueError(f"Mamba2: d_conv={d_conv} and block_len={block_len} must be >= 1")
        if kernel == "mamba_ssm" and not HAS_MAMBA_SSM:
            raise ValueError("Mamba2: kernel='mamba_ssm' was asked for but the mamba_ssm package is not importable")
        self.d_model, self.d_state, self.headdim, self.d_conv = d_model, d_state, headdim, d_conv
        self.d_inner, self.nheads, self.ngroups, self.block_len = d_inner, nheads, ngroups, block_len
        self.conv_dim = d_inner + 2 * ngroups * d_state
        self.kernel = kernel
        self.compile = compile  # the parallel pass through torch.compile (built on first use, per process)
        self.compile_step = compile  # and step (a backbone that compiles its whole step turns this off)
        self._compiled = None

        self.in_proj = nn.Linear(d_model, 2 * d_inner + 2 * ngroups * d_state + nheads, bias=bias)
        self.conv1d = nn.Conv1d(self.conv_dim, self.conv_dim, d_conv, groups=self.conv_dim, bias=conv_bias)
        # dt initialised log-uniform in [dt_min, dt_max]; the bias stores its inverse softplus.
        dt = torch.exp(torch.rand(nheads) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))
        self.A_log = nn.Parameter(torch.log(torch.empty(nheads).uniform_(*a_init_range)))
        self.D = nn.Parameter(torch.ones(nheads))
        self.norm = GatedRMSNorm(d_inner, ngroups=ngroups)
        self.out_proj = nn.Linear(d_inner, d_model, bias=bias)
        for p in (self.dt_bias, self.A_log, self.D):
            p._no_weight_decay = True  # type: ignore[attr-defined]  # read by the optimiser set-up

    # ----------------------------------------------------------------------------------------------------- state
    def init_state(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> Mamba2State:
        device = device or self.in_proj.weight.device
        dtype = dtype or self.in_proj.weight.dtype
        return Mamba2State(
            conv=torch.zeros(batch_size, self.conv_dim, self.d_conv - 1, device=device, dtype=dtype),
            ssm=torch.zeros(batch_size, self.nheads, self.headdim, self.d_state, device=device, dtype=torch.float32),
        )

    def check_state(self, state: Mamba2State, batch_size: int) -> None:
        want_conv = (batch_size, self.conv_dim, self.d_conv - 1)
        want_ssm = (batch_size, self.nheads, self.headdim, self.d_state)
        if not isinstance(state, Mamba2State):
            raise ValueError(f"Mamba2: state must be a Mamba2State, got {type(state).__name__}")
        if tuple(state.conv.shape) != want_conv or tuple(state.ssm.shape) != want_ssm:
            raise ValueError(
                f"Mamba2: state shapes conv={tuple(state.conv.shape)}, ssm={tuple(state.ssm.shape)} do not match "
                f"this layer and batch: expected conv={want_conv}, ssm={want_ssm}"
            )

    def _check_input(self, x: Tensor, rank: int, what: str) -> None:
        check_input(x, rank, self.d_model, f"Mamba2.{what}")

    def _use_fused(self, x: Tensor) -> bool:
        return self.kernel != "torch" and HAS_MAMBA_SSM and x.is_cuda

    def _split(self, zxbcdt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return torch.split(zxbcdt, [self.d_inner, self.conv_dim, self.nheads], dim=-1)

    def _ssm_inputs(self, xbc: Tensor, dt: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Split the conv output into heads; returns x (..., H, P), B, C (..., G, N), dt (..., H), A (H,)."""
        x, b, c = torch.split(xbc, [self.d_inner, self.ngroups * self.d_state, self.ngroups * self.d_state], dim=-1)
        x = x.unflatten(-1, (self.nheads, self.headdim))
        b = b.unflatten(-1, (self.ngroups, self.d_state))
        c = c.unflatten(-1, (self.ngroups, self.d_state))
        dt = F.softplus(dt.float() + self.dt_bias.float())
        a = -torch.exp(self.A_log.float())
        return x, b, c, dt, a

    # --------------------------------------------------------------------------------------------------- forward
    def forward(self, x: Tensor, state: Mamba2State | None = None) -> tuple[Tensor, Mamba2State]:
        """Parallel pass over a sequence.

        Args:
            x: (B, L, d_model).
            state: the state before x[:, 0], or None for the zero state.

        Returns:
            y: (B, L, d_model); the state after x[:, -1] (for carrying a sequence over in pieces).
        """
        self._check_input(x, 3, "forward")
        bsz, seqlen, _ = x.shape
        fresh = state is None  # a zero SSM state: the scan may skip what enters from before (ssd_chunked)
        if state is None and self._use_fused(x):
            state = self.init_state(bsz, x.device, x.dtype)  # the fused kernel takes its zeros as a tensor
        if state is not None:
            self.check_state(state, bsz)
        if getattr(self, "compile", False) and not self._use_fused(x):
            return self._compiled_fn("_parallel", x)(x, state, fresh)
        return self._parallel(x, state, fresh)

    def outputs(self, x: Tensor) -> Tensor:
        """``forward(x)[0]`` from the zero state, without the state after the last step (a history window runs
        B·L short sequences and keeps none of their states: computing them was most of its cost)."""
        self._check_input(x, 3, "outputs")
        if self._use_fused(x):
            return self.forward(x)[0]
        parallel = self._compiled_fn("_parallel", x) if getattr(self, "compile", False) else self._parallel
        return parallel(x, None, True, False)[0]

    def _compiled_fn(self, name: str, x: Tensor):
        """``torch.compile`` of method ``name``, built on first use (one graph per input shape: dynamic shapes do
        not lower for this layer on torch 2.14's inductor)."""
        return compiled_method(self, name, x)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_compiled"] = None  # compiled functions belong to their process
        return state

    def _parallel(
        self, x: Tensor, state: Mamba2State | None, fresh: bool, need_state: bool = True
    ) -> tuple[Tensor, Mamba2State | None]:
        """state may be None when fresh (the zero state); need_state=False returns None for the state after."""
        z, xbc, dt = self._split(self.in_proj(x))  # (B, L, d_inner), (B, L, conv_dim), (B, L, H)

        # Causal depthwise conv: the carried window stands in for the left padding (from a zero state, the
        # convolution's own zero padding does, without concatenating a copy of the input).
        k, seqlen = self.d_conv - 1, x.size(1)
        conv_state = None
        if fresh and seqlen == 1 and not need_state:
            # one step from a zero state (a Markovian window): only the conv's last tap sees an input
            conv = xbc.transpose(1, 2) * self.conv1d.weight[:, 0, -1:]  # (B, conv_dim, 1)
            conv = conv if self.conv1d.bias is None else conv + self.conv1d.bias[:, None]
        elif fresh:
            xt = xbc.transpose(1, 2)  # (B, conv_dim, L)
            tail = xt[..., max(seqlen - k, 0):]
            conv_state = F.pad(tail, (k - tail.size(-1), 0)) if tail.size(-1) < k else tail
            conv = F.conv1d(xt, self.conv1d.weight, self.conv1d.bias, padding=k, groups=self.conv_dim)[..., :seqlen]
        else:
            xt = torch.cat([state.conv.to(xbc.dtype), xbc.transpose(1, 2)], dim=-1)  # (B, conv_dim, d_conv-1+L)
            conv_state = xt[..., xt.size(-1) - k:]
            conv = F.conv1d(xt, self.conv1d.weight, self.conv1d.bias, groups=self.conv_dim)
        xbc = F.silu(conv).transpose(1, 2)

        xh, b, c, dt, a = self._ssm_inputs(xbc, dt)  # (B, L, H, P), (B, L, G, N) x2, (B, L, H), (H,)
        if self._use_fused(x):
            y, ssm_state = mamba_chunk_scan_combined(
                xh.contiguous(), dt.to(xh.dtype).contiguous(), a, b.contiguous(), c.contiguous(), self.block_len,
                initial_states=state.ssm.contiguous(), return_final_states=True,
            )
            ssm_state = ssm_state.float()
        else:
            y, ssm_state = ssd_chunked(
                xh * dt[..., None].to(xh.dtype), a * dt, b, c, self.block_len, None if fresh else state.ssm,
                final_state=need_state,
            )
        y = y + xh * self.D[:, None].to(y.dtype)  # (B, L, H, P)
        y = self.norm(y.flatten(-2), z)
        return self.out_proj(y), Mamba2State(conv_state, ssm_state) if need_state else None

    def step(self, x: Tensor, state: Mamba2State) -> tuple[Tensor, Mamba2State]:
        """One recurrent step.

        Args:
            x: (B, d_model), the input at the current time.
            state: the state after the previous input.

        Returns:
            y: (B, d_model); the new state.
        """
        self._check_input(x, 2, "step")
        self.check_state(state, x.size(0))
        if getattr(self, "compile_step", False) and not self._use_fused(x):
            return self._compiled_fn("_step", x)(x, state)
        return self._step(x, state)

    def _step(self, x: Tensor, state: Mamba2State) -> tuple[Tensor, Mamba2State]:
        z, xbc, dt = self._split(self.in_proj(x))  # (B, d_inner), (B, conv_dim), (B, H)
        window = torch.cat([state.conv.to(xbc.dtype), xbc[..., None]], dim=-1)  # (B, conv_dim, d_conv)
        xbc = (window * self.conv1d.weight[:, 0]).sum(-1)
        if self.conv1d.bias is not None:
            xbc = xbc + self.conv1d.bias
        xbc = F.silu(xbc)
        xh, b, c, dt, a = self._ssm_inputs(xbc, dt)  # (B, H, P), (B, G, N) x2, (B, H), (H,)
        if self._use_fused(x):
            ssm_state = state.ssm.clone()  # the kernel updates in place; keep the caller's state intact
            y = selective_state_update(
                ssm_state, xh.float(), dt[..., None].expand(-1, -1, self.headdim),
                a[:, None, None].expand(-1, self.headdim, self.d_state), b.float(), c.float(),
            ).to(xh.dtype)
        else:
            y, ssm_state = ssd_step(xh * dt[..., None].to(xh.dtype), a * dt, b, c, state.ssm)
        y = y + xh * self.D[:, None].to(y.dtype)
        y = self.norm(y.flatten(-2), z)
        return self.out_proj(y), Mamba2State(window[..., 1:], ssm_state)
