"""Diffusion Policy's CNN denoiser (Chi et al. 2023): a 1-D U-Net over the action sequence, conditioned by FiLM
on the diffusion step's embedding and the observation features.

    sample (B, T, A) -> [down: 2 residual blocks + stride-2 conv per level] -> 2 middle blocks ->
    [up: skip concat, 2 residual blocks + transposed conv] -> conv -> (B, T, A)

Each residual block is conv-GroupNorm-Mish twice; between them the condition sets a per-channel scale and bias
(FiLM). Paper sizes: down_dims (256, 512, 1024), kernel 5, 8 groups, step embedding 256.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def step_embedding(t: Tensor, dim: int) -> Tensor:
    """(B,) diffusion steps -> (B, dim) sinusoids (first half sin, second half cos)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / (half - 1))
    arg = t.float()[:, None] * freq[None]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class ConvBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class FiLMResidualBlock(nn.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1, self.block2 = ConvBlock(cin, cout, kernel, groups), ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)  # (B, cout, 1) each
        return self.block2(scale * self.block1(x) + bias) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, action_dim: int, cond_dim: int, down_dims: Sequence[int] = (256, 512, 1024), kernel: int = 5,
                 groups: int = 8, step_dim: int = 256) -> None:
        super().__init__()
        dims = [action_dim, *down_dims]
        self.step_dim = step_dim
        self.step_mlp = nn.Sequential(nn.Linear(step_dim, 4 * step_dim), nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        c = step_dim + cond_dim
        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(levels):
            last = i == len(levels) - 1
            self.down.append(nn.ModuleList([FiLMResidualBlock(cin, cout, c, kernel, groups), FiLMResidualBlock(cout, cout, c, kernel, groups),
                                             nn.Identity() if last else nn.Conv1d(cout, cout, 3, stride=2, padding=1)]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock(mid, mid, c, kernel, groups), FiLMResidualBlock(mid, mid, c, kernel, groups)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(levels[1:]):
            self.up.append(nn.ModuleList([FiLMResidualBlock(2 * cout, cin, c, kernel, groups), FiLMResidualBlock(cin, cin, c, kernel, groups),
                                          nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1)]))
        self.out = nn.Sequential(ConvBlock(down_dims[0], down_dims[0], kernel, groups), nn.Conv1d(down_dims[0], action_dim, 1))
        self.downsamplings = len(levels) - 1

    def forward(self, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """sample (B, T, A) noisy actions (T divisible by 2**(levels-1)), t (B,) steps, cond (B, cond_dim)."""
        if sample.shape[1] % (2 ** self.downsamplings):
            raise ValueError(f"ConditionalUnet1D: horizon {sample.shape[1]} must be divisible by {2 ** self.downsamplings}")
        c = torch.cat([self.step_mlp(step_embedding(t.expand(sample.shape[0]), self.step_dim)), cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, c), c)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, c)
        for res1, res2, up in self.up:
            x = up(res2(res1(torch.cat([x, skips.pop()], dim=1), c), c))
        return self.out(x).transpose(1, 2)

