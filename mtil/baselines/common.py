"""What the window-trained baselines share: observations split into normalised vectors and frames, the image
backbone, and a ``PolicyModule`` that asks the data module for windows."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from mtil.batch import OBS, WindowSpec
from mtil.module import PolicyModule
from mtil.nn.encoders import EncoderConfig, create_image_backbone, normalize_frames
from mtil.normalize import Normalizer


class ImageBackbone(nn.Module):
    """Frames (N, 3, H, W) uint8 or [0, 1] float -> features of the configured backbone, on frames normalised
    with its own statistics (``ImageEncoder``'s backbone without its projection, chunking and caching).
    Returns (N, C, h, w) feature maps (no global pooling), as ACT's tokens and Diffusion Policy's spatial softmax
    need."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        self.net, self.channels, mean, std = create_image_backbone(cfg, feature_map=True)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.frozen = cfg.frozen
        if self.frozen:
            self.net.requires_grad_(False)

    def train(self, mode: bool = True) -> "ImageBackbone":
        super().train(mode)
        if self.frozen:
            self.net.eval()
        return self

    def forward(self, frames: Tensor) -> Tensor:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return self.net(normalize_frames(frames, self.mean, self.std))


class WindowPolicy(nn.Module):
    """Base of the baselines: observation spec, normaliser, and the split of raw observations.

    Subclasses set ``window`` (``WindowSpec``: what a training window holds), ``chunk_size`` (actions per
    prediction at control time), ``default_aggregation`` and implement ``loss(batch)`` and ``step``.
    """

    window: WindowSpec
    default_aggregation: dict[str, Any]

    def __init__(self, obs_spec: Mapping[str, Sequence[int]], action_dim: int, action_range: bool = False) -> None:
        super().__init__()
        if action_dim < 1:
            raise ValueError(f"{type(self).__name__}: action_dim={action_dim} must be >= 1")
        self.obs_spec = {k: tuple(int(d) for d in s) for k, s in obs_spec.items()}
        self.action_dim = action_dim
        self.vector_keys = [k for k, s in self.obs_spec.items() if len(s) == 1]
        self.cameras = [k for k, s in self.obs_spec.items() if len(s) == 3]
        other = sorted(set(self.obs_spec) - set(self.vector_keys) - set(self.cameras))
        if other:
            raise ValueError(f"{type(self).__name__}: observations must be vectors (D,) or cameras (3, H, W), got {other}")
        self.normalizer = Normalizer({k: self.obs_spec[k][0] for k in self.vector_keys}, action_dim, action_range)

    def split(self, obs: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Raw observations -> (normalised vectors, frames as given)."""
        norm = self.normalizer.normalize_obs({k: obs[k] for k in self.vector_keys})
        return {k: norm[k] for k in self.vector_keys}, {k: obs[k] for k in self.cameras}

    def init_state(self, batch_size: int, device: torch.device | None = None) -> Any:
        return None


class WindowModule(PolicyModule):
    """``PolicyModule`` for a ``WindowPolicy``: at set-up the data module is asked for the policy's windows
    (``use_windows``), so switching a config to a baseline changes only its ``model`` section. The loss is the
    policy's own (``policy.loss(batch)``); ``chunk_padding`` and ``loss`` of ``PolicyModule`` do not apply."""

    def setup(self, stage: str) -> None:
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is not None:
            if not hasattr(dm, "use_windows"):
                raise ValueError(f"{type(dm).__name__} cannot serve training windows, which {type(self.policy).__name__} needs")
            dm.use_windows(self.policy.window)
        super().setup(stage)

    def model_step(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None, Tensor | None]:
        return self.policy.loss(batch)

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        """The actions each window gives at control time, in environment units: (B, K, A)."""
        return self.policy.predict_window(batch[OBS])
