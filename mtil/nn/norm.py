"""Normalisation layers shared by the backbones."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class RMSNorm(nn.Module):
    """Root-mean-square norm with a learned scale, computed in fp32 (Zhang & Sennrich 2019)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        # one fused kernel (a handful of eager ops otherwise: it matters in the per-step control loop)
        return F.rms_norm(x.float(), (x.size(-1),), self.weight.float(), self.eps).to(x.dtype)


class GatedRMSNorm(nn.Module):
    """Mamba-2's output norm: RMSNorm(y * silu(z)), normalised per group of ``dim // ngroups`` channels.

    Gating before the norm follows upstream Mamba-2 (``norm_before_gate=False``); the per-group statistics
    keep the layer's output independent of how channels are sharded across tensor-parallel ranks.
    """

    def __init__(self, dim: int, ngroups: int = 1, eps: float = 1e-5) -> None:
        super().__init__()
        if dim % ngroups:
            raise ValueError(f"GatedRMSNorm: dim={dim} is not divisible by ngroups={ngroups}")
        self.eps = eps
        self.ngroups = ngroups
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, y: Tensor, z: Tensor) -> Tensor:
        shape = y.shape
        g = (y.float() * F.silu(z.float())).view(*shape[:-1], self.ngroups, shape[-1] // self.ngroups)
        g = F.rms_norm(g, (g.size(-1),), eps=self.eps).view(shape)  # statistics per group
        return (g * self.weight.float()).to(y.dtype)
