"""ACT (Zhao et al. 2023) as a baseline in the same harness: trained on windows (the observation at t, the chunk
a_{t:t+K} with ACT's ``is_pad`` past the episode's end), L1 + KL-weighted CVAE loss, temporal ensembling at
control time (m = 0.01). The network is ``mtil.nn.act.ACTNetwork``.

Paper sizes (``ACTModule`` defaults): K = 100, hidden 512, feed-forward 3200, 8 heads, 4 encoder layers,
1 decoder layer used (of ACT's 7), CVAE latent 32, dropout 0.1, KL weight 10, AdamW lr 1e-5 (backbone 1e-5),
weight decay 1e-4, batch 8, ResNet-18 with frozen batch norm on ImageNet-normalised frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from mtil.baselines.common import ImageBackbone, WindowModule, WindowPolicy
from mtil.batch import ACTION, ACTION_VALID, OBS, WindowSpec, check_observations
from mtil.nn.act import ACTNetwork, act_l1, kl_divergence
from mtil.nn.encoders import EncoderConfig


class ACTPolicy(WindowPolicy):
    """
    Args:
        obs_spec, action_dim: as ``MTILPolicy``.
        chunk_size: K.
        proprio_keys: vector keys the CVAE encoder conditions on (None: all vector keys; ACT: qpos).
        hidden, ff, heads, enc_layers, dec_layers, vae_layers, latent_dim, dropout: ``ACTNetwork``.
        kl_weight: weight of the KL term (ACT: 10).
        image_backbone, pretrained, norm: the camera backbone (``EncoderConfig`` fields; ACT: ``resnet18``,
            ImageNet weights, ``frozen_bn``); its feature map becomes one token per cell (the small CNN: 64
            channels at 1/8 of the frame's size).
        windows_per_batch: windows per training batch (ACT: 8).
    """

    default_aggregation = {"mode": "temporal", "m": 0.01}

    def __init__(self, obs_spec: Mapping[str, Sequence[int]], action_dim: int, chunk_size: int = 100,
                 proprio_keys: list[str] | None = None, hidden: int = 512, ff: int = 3200, heads: int = 8,
                 enc_layers: int = 4, dec_layers: int = 1, vae_layers: int = 4, latent_dim: int = 32,
                 dropout: float = 0.1, kl_weight: float = 10.0, image_backbone: str = "resnet18",
                 pretrained: bool = False, norm: str = "frozen_bn", windows_per_batch: int = 8) -> None:
        super().__init__(obs_spec, action_dim)
        self.init_kwargs = dict(obs_spec={k: list(v) for k, v in self.obs_spec.items()}, action_dim=action_dim,
                                chunk_size=chunk_size, proprio_keys=proprio_keys, hidden=hidden, ff=ff, heads=heads,
                                enc_layers=enc_layers, dec_layers=dec_layers, vae_layers=vae_layers,
                                latent_dim=latent_dim, dropout=dropout, kl_weight=kl_weight,
                                image_backbone=image_backbone, pretrained=pretrained, norm=norm, windows_per_batch=windows_per_batch)
        self.chunk_size, self.kl_weight = chunk_size, kl_weight
        self.window = WindowSpec(obs_steps=1, action_start=0, action_steps=chunk_size, pad_after=None,
                                 batch_size=windows_per_batch)
        backbone = None
        if self.cameras:
            backbone = ImageBackbone(EncoderConfig(image_backbone=image_backbone, pretrained=pretrained, norm=norm))
        self.net = ACTNetwork(
            {k: self.obs_spec[k][0] for k in self.vector_keys},
            self.vector_keys if proprio_keys is None else proprio_keys, self.cameras, action_dim, chunk_size, hidden,
            ff, heads, enc_layers, dec_layers, vae_layers, latent_dim, dropout, backbone,
            backbone.channels if backbone is not None else 0,
        )

    def loss(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(L1 + kl_weight·KL, valid action entries, predicted chunk, target chunk, valid) in normalised units."""
        check_observations(self.obs_spec, batch[OBS], 2, "ACTPolicy")
        vectors, images = self.split({k: v[:, -1] for k, v in batch[OBS].items()})
        target = self.normalizer.normalize_action(batch[ACTION])
        valid = batch[ACTION_VALID]
        pred, mu, logvar = self.net(vectors, images, target, ~valid)
        loss = act_l1(pred, target, ~valid) + self.kl_weight * kl_divergence(mu, logvar)
        return loss, valid.sum(), pred, target, valid

    def predict_window(self, obs: Mapping[str, Tensor]) -> Tensor:
        return self.step({k: v[:, -1] for k, v in obs.items()}, None)[0]

    @torch.no_grad()
    def step(self, obs: Mapping[str, Tensor], state: Any, predict: bool = True) -> tuple[Tensor | None, Any]:
        """Markovian: the chunk (B, K, A) in environment units from the current observation, z = 0."""
        check_observations(self.obs_spec, obs, 1, "ACTPolicy")
        if not predict:
            return None, state
        vectors, images = self.split(obs)
        pred, _, _ = self.net(vectors, images)
        return self.normalizer.unnormalize_action(pred), state


class ACTModule(WindowModule):
    """ACT trained with ``PolicyModule``'s loop. Args: ``ACTPolicy``'s, then the optimiser's (``lr``,
    ``weight_decay``, ``betas``, ``warmup_steps``, ``schedule_steps``, ``min_lr_ratio``); ACT's own schedule is a
    constant lr 1e-5 (``warmup_steps: 0``, ``min_lr_ratio: 1``), AdamW with weight decay 1e-4."""

    def __init__(self, obs_spec: dict[str, list[int]], action_dim: int, chunk_size: int = 100,
                 proprio_keys: list[str] | None = None, hidden: int = 512, ff: int = 3200, heads: int = 8,
                 enc_layers: int = 4, dec_layers: int = 1, vae_layers: int = 4, latent_dim: int = 32,
                 dropout: float = 0.1, kl_weight: float = 10.0, image_backbone: str = "resnet18",
                 pretrained: bool = False, norm: str = "frozen_bn", windows_per_batch: int = 8, lr: float = 1e-5,
                 weight_decay: float = 1e-4, betas: tuple[float, float] = (0.9, 0.999), warmup_steps: int = 0,
                 schedule_steps: int | None = None, min_lr_ratio: float = 1.0,
                 cached_features: list[str] | None = None) -> None:
        if cached_features:
            raise ValueError("ACTModule: cached camera features are not supported (ACT fine-tunes its backbone)")
        policy = ACTPolicy(obs_spec, action_dim, chunk_size, proprio_keys, hidden, ff, heads, enc_layers, dec_layers,
                           vae_layers, latent_dim, dropout, kl_weight, image_backbone, pretrained, norm, windows_per_batch)
        super().__init__(policy, loss="l1", chunk_padding="mask", lr=lr, weight_decay=weight_decay, betas=betas,
                         warmup_steps=warmup_steps, schedule_steps=schedule_steps, min_lr_ratio=min_lr_ratio)
        self.save_hyperparameters()
