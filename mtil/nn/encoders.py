"""Observation encoders: an MLP for low-dimensional vectors, CNN/ViT encoders for camera images.

Image trajectories are large: 8 trajectories x 400 frames x 3 cameras is ~10k images, which no encoder can take
in one pass. ``ImageEncoder`` therefore runs over the frames in chunks of ``frame_chunk``: a frozen encoder under
``no_grad`` (activation memory ~ one chunk), a trainable one optionally with activation checkpointing (memory
~ one chunk's activations plus the (N, features) outputs, at the price of a second forward in backward).
Without checkpointing a trainable ResNet-18 keeps ~2.5 MB of activations per 224x224 frame, i.e. ~25 GB for
the batch above; with checkpointing that drops to one chunk's worth (~1.3 GB for 512 frames) plus the outputs.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from mtil.nn.pretrained import load_pretrained, skipping

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class EncoderConfig:
    """How observations become the per-step encoding x_t.

    Low-dimensional keys:
        lowdim_hidden, lowdim_layers: the MLP applied to the concatenated (normalised) vectors.
    Cameras:
        image_backbone: ``small_cnn`` (trains quickly on a CPU) or any timm model name, e.g. ``resnet18`` or
            ``vit_small_patch14_dinov2``.
        pretrained: load the timm weights: from ``weights``, else timm's local caches, else the hub when it
            answers; offline and with no copy, start-up stops within seconds saying so (``mtil.nn.pretrained``).
        weights: a local state-dict file or a folder holding one (a Hugging Face hub-cache layout works), checked
            key by key and shape by shape; implies pretrained weights (and ``norm: auto`` -> ``frozen_bn``).
        frozen: keep the image backbone fixed (runs under no_grad, in eval mode).
        image_features: size of each camera's projected feature.
        share_image_encoder: one backbone for all cameras (as ACT does) or one per camera.
        frame_chunk: frames per encoder pass (bounds activation memory, see the module docstring).
        checkpointing: activation checkpointing of trainable image backbones.
        norm: the backbone's batch norms: ``frozen_bn`` (fixed statistics and affine, as ACT's ResNet),
            ``group`` (GroupNorm with C/16 groups, as robomimic), ``batch`` (left as they are: train-mode
            statistics over the batch's valid frames; not with ``checkpointing``, which would update them twice);
            ``auto``: ``frozen_bn`` for pretrained weights, else ``group``.
        timm_kwargs: extra keyword arguments for ``timm.create_model`` (e.g. ``{"dynamic_img_size": true}``).
        pool: how a backbone's feature map becomes a vector: ``avg`` (global average; the small CNN's 4x4 grid)
            or ``spatial_softmax`` (``keypoints`` expected (x, y) positions, robomimic's visual core).
        crop: (H, W) random crop of every frame in training, centre crop in evaluation and rollouts (robomimic:
            84x84 frames cropped to 76x76); None: frames as they come.
        channels_last: run the backbone in channels-last memory format (faster convolutions on many CPUs; see
            ``benchmarks/encoder_throughput.py``). Mixed precision is the trainer's: ``trainer.precision: bf16-mixed``.
    """

    lowdim_hidden: int = 256
    lowdim_layers: int = 2
    image_backbone: str = "small_cnn"
    pretrained: bool = False
    weights: str | None = None
    frozen: bool = False
    image_features: int = 256
    share_image_encoder: bool = True
    frame_chunk: int = 512
    checkpointing: bool = False
    norm: Literal["auto", "frozen_bn", "group", "batch"] = "auto"
    timm_kwargs: dict[str, Any] = field(default_factory=dict)
    pool: Literal["avg", "spatial_softmax"] = "avg"
    keypoints: int = 32
    crop: list[int] | None = None
    channels_last: bool = False

    def __post_init__(self) -> None:
        if self.pool not in ("avg", "spatial_softmax"):
            raise ValueError(f"EncoderConfig.pool must be avg or spatial_softmax, got {self.pool!r}")
        if self.crop is not None and (len(self.crop) != 2 or min(self.crop) < 1):
            raise ValueError(f"EncoderConfig.crop must be [H, W] with both >= 1, got {self.crop!r}")
        if self.frame_chunk < 1:
            raise ValueError(f"EncoderConfig.frame_chunk must be >= 1, got {self.frame_chunk}")
        if self.norm not in ("auto", "frozen_bn", "group", "batch"):
            raise ValueError(f"EncoderConfig.norm must be auto, frozen_bn, group or batch, got {self.norm!r}")
        if self.norm == "batch" and self.checkpointing and not self.frozen:
            raise ValueError("EncoderConfig: norm 'batch' with checkpointing would update the batch-norm statistics "
                             "twice per step (forward and recomputation); use frozen_bn or group")

    @property
    def resolved_norm(self) -> str:
        return ("frozen_bn" if self.pretrained or self.weights else "group") if self.norm == "auto" else self.norm


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int) -> nn.Sequential:
    dims = [in_dim] + [hidden] * (layers - 1) + [out_dim]
    mods: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        mods.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            mods.append(nn.GELU())
    return nn.Sequential(*mods)


class SmallCNN(nn.Module):
    """A four-layer CNN (~100k parameters) for quick CPU training on small images: a (64, 4, 4) grid flattened,
    or with ``feature_map`` its (64, H/8, W/8) map (for a spatial softmax)."""

    def __init__(self, feature_map: bool = False) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.GroupNorm(8, 32), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GroupNorm(8, 64), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.GroupNorm(8, 64), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1, padding=1), nn.ReLU(),
            *(() if feature_map else (nn.AdaptiveAvgPool2d(4), nn.Flatten())),
        )
        self.num_features = 64 if feature_map else 64 * 16
        self.mean, self.std = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def group_norm_for(channels: int) -> nn.GroupNorm:
    """GroupNorm with channels // 16 groups (robomimic's choice), or the largest divisor below it."""
    groups = max(channels // 16, 1)
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


def replace_batch_norms(net: nn.Module, norm: str) -> nn.Module:
    """The backbone's BatchNorm2d layers as ``norm`` asks (``frozen_bn``: timm's frozen layers, which keep the
    loaded statistics and affine and never update them; ``group``: GroupNorm)."""
    if norm == "batch":
        return net
    if norm == "frozen_bn":
        from timm.layers import freeze_batch_norm_2d

        return freeze_batch_norm_2d(net)
    for name, child in list(net.named_children()):
        if type(child) is nn.BatchNorm2d:
            setattr(net, name, group_norm_for(child.num_features))
        elif isinstance(child, nn.modules.batchnorm._BatchNorm):
            raise ValueError(f"EncoderConfig.norm 'group': cannot replace {type(child).__name__} at {name!r}; use frozen_bn")
        else:
            replace_batch_norms(child, norm)
    return net


def create_image_backbone(cfg: EncoderConfig, feature_map: bool = False) -> tuple[nn.Module, int, tuple[float, ...], tuple[float, ...]]:
    """Returns (module, feature size or channels, mean, std) for the configured backbone; ``feature_map``: the
    module returns (N, C, h, w) maps instead of vectors."""
    if cfg.image_backbone == "small_cnn":
        net = SmallCNN(feature_map=feature_map)
        return net, net.num_features, net.mean, net.std
    import timm  # heavy import, only when a timm model is asked for

    if feature_map:
        cfg = EncoderConfig(**{**vars(cfg), "timm_kwargs": {**cfg.timm_kwargs, "global_pool": ""}})

    # num_classes=0 gives pooled features; pretrained weights from a local file or cache (mtil.nn.pretrained),
    # downloaded by timm only when there is none and the hub answers
    net = timm.create_model(cfg.image_backbone, pretrained=False, num_classes=0, **cfg.timm_kwargs)
    if (cfg.pretrained or cfg.weights) and not load_pretrained(net, cfg.image_backbone, cfg.weights, cfg.pretrained) \
            and not skipping():
        net = timm.create_model(cfg.image_backbone, pretrained=True, num_classes=0, **cfg.timm_kwargs)
    net = replace_batch_norms(net, cfg.resolved_norm)
    pcfg = getattr(net, "pretrained_cfg", {}) or {}
    mean = tuple(pcfg.get("mean", IMAGENET_MEAN))
    std = tuple(pcfg.get("std", IMAGENET_STD))
    return net, int(net.num_features), mean, std


class SpatialSoftmax(nn.Module):
    """Feature map (B, C, h, w) -> (B, 2·keypoints): the expected (x, y) in [-1, 1] of each of ``keypoints``
    softmax maps (a 1x1 conv picks them), as robomimic's visual encoder does."""

    def __init__(self, channels: int, keypoints: int = 32) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, 1)

    def forward(self, feat: Tensor) -> Tensor:
        maps = self.proj(feat)
        b, k, h, w = maps.shape
        attn = maps.flatten(2).softmax(-1)  # (B, k, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=feat.device), torch.linspace(-1, 1, w, device=feat.device), indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], dim=-1).to(attn)  # (h*w, 2)
        return (attn @ grid).reshape(b, 2 * k)


def crop_frames(frames: Tensor, size: tuple[int, int], random: bool) -> Tensor:
    """(N, C, H, W) -> (N, C, h, w): each frame at its own random offset (from torch's global generator on the
    frames' device), or all at the centre."""
    n, _, H, W = frames.shape
    h, w = size
    if (h, w) == (H, W):
        return frames
    if h > H or w > W:
        raise ValueError(f"EncoderConfig.crop {list(size)} is larger than the frames ({H}x{W})")
    if not random:
        top, left = (H - h) // 2, (W - w) // 2
        return frames[:, :, top : top + h, left : left + w]
    top = torch.randint(0, H - h + 1, (n, 1), device=frames.device)
    left = torch.randint(0, W - w + 1, (n, 1), device=frames.device)
    rows = (top + torch.arange(h, device=frames.device))[:, None, :, None]   # (N, 1, h, 1)
    cols = (left + torch.arange(w, device=frames.device))[:, None, None, :]  # (N, 1, 1, w)
    idx = torch.arange(n, device=frames.device)[:, None, None, None]
    chans = torch.arange(frames.shape[1], device=frames.device)[None, :, None, None]
    return frames[idx, chans, rows, cols]


def normalize_frames(frames: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """uint8 (0..255) or [0, 1] float frames -> float input standardised with a backbone's mean and std."""
    x = frames.float()
    if frames.dtype == torch.uint8:
        x = x / 255.0
    return (x - mean) / std


class ImageEncoder(nn.Module):
    """(..., 3, H, W) uint8 or [0, 1] float frames -> (..., out_features), evaluated in chunks of frames."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        maps = cfg.pool == "spatial_softmax"
        self.backbone, feats, mean, std = create_image_backbone(cfg, feature_map=maps)
        self.pool = SpatialSoftmax(feats, cfg.keypoints) if maps else nn.Identity()
        feats = 2 * cfg.keypoints if maps else feats
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.proj = nn.Linear(feats, cfg.image_features)
        if cfg.frozen:
            self.backbone.requires_grad_(False)
        if cfg.channels_last:
            self.backbone.to(memory_format=torch.channels_last)

    def train(self, mode: bool = True) -> "ImageEncoder":
        super().train(mode)
        if self.cfg.frozen:
            self.backbone.eval()  # frozen batch-norm statistics stay fixed
        return self

    @property
    def feature_dim(self) -> int:
        return self.proj.in_features

    def _features(self, frames: Tensor) -> Tensor:
        x = normalize_frames(frames, self.mean, self.std)
        if self.cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.pool(self.backbone(x))

    def _crop(self, frames: Tensor, random: bool) -> Tensor:
        return crop_frames(frames, tuple(self.cfg.crop), random) if self.cfg.crop else frames

    @torch.no_grad()
    def backbone_features(self, frames: Tensor) -> Tensor:
        """(N, 3, H, W) frames -> (N, feature_dim) backbone features, in chunks (for caching frozen features)."""
        was = self.backbone.training
        self.backbone.eval()
        frames = self._crop(frames, random=False)  # cached features are the evaluation's (centre crop)
        out = torch.cat([self._features(c) for c in frames.split(self.cfg.frame_chunk)]) if len(frames) else frames.new_zeros(0, self.feature_dim)
        self.backbone.train(was)
        return out.float()

    def forward(self, images: Tensor, cached: bool = False, mask: Tensor | None = None) -> Tensor:
        """Frames (..., 3, H, W), or with ``cached`` the frozen backbone's features (..., feature_dim).

        ``mask`` (the leading dims, True = a real step): only those frames go through the backbone; padded steps
        get zeros, so padding costs no compute and cannot reach a real step through batch statistics."""
        if cached:
            return self.proj(images.float())
        if mask is not None:
            lengths = mask.sum(-1) if mask.ndim == 2 else None
            if lengths is not None and bool((mask == (torch.arange(mask.size(1), device=mask.device) < lengths[:, None])).all()):
                # padding at the end (the batch layout): each trajectory's real steps are a view, so the frames
                # are never gathered into a copy (at 480x640 that copy would be 0.92 MB per frame)
                views = [images[b, :n] for b, n in enumerate(lengths.tolist()) if n]
                feats = self._encode(views)
            else:
                feats = self(images[mask])
            out = feats.new_zeros(*mask.shape, feats.size(-1))  # in the dtype autocast gives it (bf16 under bf16-mixed)
            out[mask] = feats
            return out
        lead = images.shape[:-3]
        return self._encode([images.reshape(-1, *images.shape[-3:])]).view(*lead, -1)

    def _encode(self, groups: list[Tensor]) -> Tensor:
        """(sum of N_i, out_features) for frame groups (N_i, 3, H, W), in chunks of at most ``frame_chunk``
        frames; a chunk is cut from one group (a view: frames are never concatenated)."""
        outs = []
        for frames in groups:
            for chunk in frames.split(self.cfg.frame_chunk):
                chunk = self._crop(chunk, random=self.training)
                if self.cfg.frozen:
                    with torch.no_grad():
                        outs.append(self._features(chunk))
                elif self.cfg.checkpointing and torch.is_grad_enabled():
                    outs.append(checkpoint(self._features, chunk, use_reentrant=False))
                else:
                    outs.append(self._features(chunk))
        ref = groups[0] if groups else None
        feats = torch.cat(outs) if outs else torch.zeros(0, self.proj.in_features, device=ref.device if ref is not None else None)
        return self.proj(feats)


class ObservationEncoder(nn.Module):
    """Fuses every observation key into one vector per step.

    ``obs_spec`` maps a key to its per-step shape: (D,) for a vector, (3, H, W) for a camera.
    Input: a dict of (B, L, *shape) tensors (already normalised); output: (B, L, out_dim).
    """

    def __init__(self, obs_spec: dict[str, tuple[int, ...]], out_dim: int, cfg: EncoderConfig) -> None:
        super().__init__()
        self.lowdim_keys = sorted(k for k, s in obs_spec.items() if len(s) == 1)
        self.image_keys = sorted(k for k, s in obs_spec.items() if len(s) == 3)
        bad = [k for k, s in obs_spec.items() if len(s) not in (1, 3) or (len(s) == 3 and s[0] != 3)]
        if bad or not obs_spec:
            raise ValueError(
                f"ObservationEncoder: each observation must be a vector (D,) or an image (3, H, W); got "
                f"{ {k: tuple(obs_spec[k]) for k in bad} if bad else 'no observation keys'}"
            )
        fused = 0
        self.lowdim = None
        if self.lowdim_keys:
            in_dim = sum(obs_spec[k][0] for k in self.lowdim_keys)
            self.lowdim = mlp(in_dim, cfg.lowdim_hidden, cfg.lowdim_hidden, cfg.lowdim_layers)
            fused += cfg.lowdim_hidden
        self.images = nn.ModuleDict()
        if self.image_keys:
            if cfg.share_image_encoder:
                shared = ImageEncoder(cfg)
                self.images.update({k: shared for k in self.image_keys})
            else:
                self.images.update({k: ImageEncoder(cfg) for k in self.image_keys})
            fused += cfg.image_features * len(self.image_keys)
        self.fuse = nn.Sequential(nn.Linear(fused, out_dim), nn.LayerNorm(out_dim))

    def forward(self, obs: dict[str, Tensor], cached: Collection[str] = (), mask: Tensor | None = None) -> Tensor:
        """``cached``: cameras given as their frozen backbone's features (..., feature_dim) instead of frames;
        ``mask``: the real (unpadded) steps, the only frames the image backbones see."""
        parts = []
        if self.lowdim is not None:
            parts.append(self.lowdim(torch.cat([obs[k].float() for k in self.lowdim_keys], dim=-1)))
        for k in self.image_keys:
            parts.append(self.images[k](obs[k], cached=k in cached, mask=mask))
        return self.fuse(torch.cat(parts, dim=-1))
