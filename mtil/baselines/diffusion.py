"""Diffusion Policy (Chi et al. 2023), CNN variant, as a baseline in the same harness.

Training windows hold the last ``obs_steps`` observations (2) and ``horizon`` actions (16) starting at the oldest
of them, edge actions repeated (at most ``n_action_steps - 1`` past the end, as Diffusion Policy's sampler); the
loss is the MSE between the added and the predicted noise (epsilon prediction) at a uniformly drawn DDPM step
(100 steps, ``squaredcos_cap_v2`` betas: ``diffusers``' ``DDPMScheduler``), on actions mapped to [-1, 1] by the
data's per-dimension min and max (Diffusion Policy's normalisation; its sampler clips to [-1, 1]). The denoiser is
``mtil.nn.unet1d.ConditionalUnet1D`` conditioned (FiLM) on the flattened observation features of the window.
At control time: the last ``obs_steps`` observations (the first repeated at an episode's start), the full
reverse process (``inference_steps`` DDPM steps, or DDIM with fewer), and the actions from the current step on
executed open loop for ``n_action_steps`` (8) before the next query. An exponential moving average of the
weights (Diffusion Policy's EMA: decay 1 - (1 + step)^-0.75, at most 0.9999) is what validation, rollouts,
checkpoints and ``evaluate`` use.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtil.baselines.common import ImageBackbone, WindowModule, WindowPolicy
from mtil.batch import ACTION, OBS, WindowSpec, check_observations
from mtil.nn.encoders import EncoderConfig
from mtil.nn.encoders import SpatialSoftmax
from mtil.nn.unet1d import ConditionalUnet1D


def make_scheduler(kind: str, train_steps: int) -> Any:
    from diffusers import DDIMScheduler, DDPMScheduler

    cls = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler}.get(kind)
    if cls is None:
        raise ValueError(f"DiffusionPolicy: scheduler must be 'ddpm' or 'ddim', got {kind!r}")
    return cls(num_train_timesteps=train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
               prediction_type="epsilon")


class CameraFeatures(nn.Module):
    """A camera's frames -> a feature vector: backbone map -> spatial softmax keypoints -> linear (robomimic's
    visual core, as Diffusion Policy uses it), for the small CNN's map as for ResNet-18's."""

    def __init__(self, cfg: EncoderConfig, out: int = 64, keypoints: int = 32) -> None:
        super().__init__()
        self.backbone = ImageBackbone(cfg)
        self.pool = SpatialSoftmax(self.backbone.channels, keypoints)
        self.proj = nn.Linear(2 * keypoints, out)

    def forward(self, frames: Tensor) -> Tensor:
        return self.proj(self.pool(self.backbone(frames)))


class DiffusionPolicy(WindowPolicy):
    """
    Args:
        obs_spec, action_dim: as ``MTILPolicy``.
        obs_steps, horizon, n_action_steps: observation history (2), predicted actions (16), executed (8).
        down_dims, kernel, groups, step_dim: ``ConditionalUnet1D`` ((256, 512, 1024), 5, 8, 256).
        train_steps: DDPM steps in training (100); scheduler, inference_steps: ``ddpm`` with 100, or ``ddim``
            with fewer (e.g. 10) at control time.
        image_backbone, pretrained, norm, image_features: cameras (``resnet18`` with GroupNorm, 64 features each).
        windows_per_batch: windows per training batch (Diffusion Policy: 256 low-dim, 64 images).
        pad_after: actions a window may have past the episode's end; -1: Diffusion Policy's n_action_steps - 1,
            so the last horizon - n_action_steps - obs_steps + 1 steps of an episode (7) are never a window's
            current step (negligible on long episodes, most of a 10-step one); None: every step is a window.
    """

    def __init__(self, obs_spec: Mapping[str, Sequence[int]], action_dim: int, obs_steps: int = 2, horizon: int = 16,
                 n_action_steps: int = 8, down_dims: list[int] | None = None, kernel: int = 5, groups: int = 8,
                 step_dim: int = 256, train_steps: int = 100, scheduler: str = "ddpm", inference_steps: int = 100,
                 image_backbone: str = "resnet18", pretrained: bool = False, norm: str = "group",
                 image_features: int = 64, windows_per_batch: int = 256, pad_after: int | None = -1) -> None:
        super().__init__(obs_spec, action_dim, action_range=True)  # actions in [-1, 1], as the sampler clips them
        down_dims = list(down_dims or [256, 512, 1024])
        if not 1 <= n_action_steps <= horizon - obs_steps + 1:
            raise ValueError(f"DiffusionPolicy: n_action_steps={n_action_steps} must be in [1, horizon - obs_steps + 1 = "
                             f"{horizon - obs_steps + 1}]")
        if not 1 <= inference_steps <= train_steps:
            raise ValueError(f"DiffusionPolicy: inference_steps={inference_steps} must be in [1, train_steps={train_steps}]")
        self.init_kwargs = dict(obs_spec={k: list(v) for k, v in self.obs_spec.items()}, action_dim=action_dim,
                                obs_steps=obs_steps, horizon=horizon, n_action_steps=n_action_steps, down_dims=down_dims,
                                kernel=kernel, groups=groups, step_dim=step_dim, train_steps=train_steps,
                                scheduler=scheduler, inference_steps=inference_steps, image_backbone=image_backbone,
                                pretrained=pretrained, norm=norm, image_features=image_features, windows_per_batch=windows_per_batch,
                                pad_after=pad_after)
        self.obs_steps, self.horizon, self.n_action_steps = obs_steps, horizon, n_action_steps
        self.chunk_size = n_action_steps  # what one query gives the aggregator
        self.default_aggregation = {"mode": "chunk", "query_every": n_action_steps}
        self.window = WindowSpec(obs_steps=obs_steps, action_start=-(obs_steps - 1), action_steps=horizon,
                                 pad_after=n_action_steps - 1 if pad_after == -1 else pad_after, batch_size=windows_per_batch)
        self.train_steps, self.inference_steps = train_steps, inference_steps
        self.noise = make_scheduler("ddpm", train_steps)
        self.sampler = make_scheduler(scheduler, train_steps)
        cfg = EncoderConfig(image_backbone=image_backbone, pretrained=pretrained, norm=norm)
        self.camera_features = nn.ModuleDict({c: CameraFeatures(cfg, image_features) for c in self.cameras})
        per_step = sum(self.obs_spec[k][0] for k in self.vector_keys) + image_features * len(self.cameras)
        self.unet = ConditionalUnet1D(action_dim, per_step * obs_steps, down_dims, kernel, groups, step_dim)

    def condition(self, obs: Mapping[str, Tensor]) -> Tensor:
        """Raw window observations (B, obs_steps, ...) -> (B, obs_steps · per-step features)."""
        vectors, images = self.split(obs)
        parts = [vectors[k] for k in self.vector_keys]
        for cam, frames in images.items():
            b, n = frames.shape[:2]
            parts.append(self.camera_features[cam](frames.flatten(0, 1)).view(b, n, -1))
        return torch.cat(parts, dim=-1).flatten(1)

    def loss(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, None, None, None]:
        """Epsilon-prediction MSE at random DDPM steps; ``generator`` fixes the noise (validation)."""
        check_observations(self.obs_spec, batch[OBS], 2, "DiffusionPolicy")
        actions = self.normalizer.normalize_action(batch[ACTION])  # (B, horizon, A)
        if actions.shape[1] != self.horizon:
            raise ValueError(f"DiffusionPolicy: window has {actions.shape[1]} actions, horizon is {self.horizon}")
        cond = self.condition(batch[OBS])
        noise = torch.randn(actions.shape, generator=generator, device=actions.device) if generator is not None \
            else torch.randn_like(actions)
        t = torch.randint(0, self.train_steps, (actions.shape[0],), device=actions.device, generator=generator)
        noisy = self.noise.add_noise(actions, noise, t)
        loss = F.mse_loss(self.unet(noisy, t, cond), noise)
        return loss, torch.tensor(actions.numel(), device=actions.device), None, None, None

    def predict_window(self, obs: Mapping[str, Tensor]) -> Tensor:
        """Window observations (B, obs_steps, ...) -> the executed actions (B, n_action_steps, A), env units."""
        start = self.obs_steps - 1
        return self.normalizer.unnormalize_action(self.sample(obs))[:, start : start + self.n_action_steps]

    @torch.no_grad()
    def sample(self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """Window observations (B, obs_steps, ...) -> (B, horizon, A) actions in normalised units."""
        cond = self.condition(obs)
        b = cond.shape[0]
        x = torch.randn((b, self.horizon, self.action_dim), generator=generator, device=cond.device)
        self.sampler.set_timesteps(self.inference_steps)
        for t in self.sampler.timesteps:
            eps = self.unet(x, t.to(cond.device).expand(b), cond)
            x = self.sampler.step(eps, t, x, generator=generator).prev_sample
        return x

    def init_state(self, batch_size: int, device: torch.device | None = None) -> Any:
        return None  # the observation history; filled with the first observation at the first step

    @torch.no_grad()
    def step(self, obs: Mapping[str, Tensor], state: Any, predict: bool = True) -> tuple[Tensor | None, Any]:
        """state: {key: (B, obs_steps, ...)} the last observations. Returns the next ``n_action_steps`` actions
        (B, n_action_steps, A) in environment units when ``predict``."""
        check_observations(self.obs_spec, obs, 1, "DiffusionPolicy")
        if state is None:
            state = {k: v[:, None].expand(-1, self.obs_steps, *v.shape[1:]).clone() for k, v in obs.items()}
        else:
            state = {k: torch.cat([state[k][:, 1:], obs[k][:, None]], dim=1) for k in obs}
        if not predict:
            return None, state
        return self.predict_window(state), state  # the horizon starts at the oldest observation


class EMA:
    """Diffusion Policy's EMA of the weights: decay 1 - (1 + step / inv_gamma)^-power clipped to [0, max_decay]."""

    def __init__(self, power: float = 0.75, inv_gamma: float = 1.0, max_decay: float = 0.9999) -> None:
        self.power, self.inv_gamma, self.max_decay = power, inv_gamma, max_decay

    def decay(self, step: int) -> float:
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        return min(max(value, 0.0), self.max_decay)

    @torch.no_grad()
    def update(self, average: nn.Module, model: nn.Module, step: int) -> None:
        d = self.decay(step)
        for a, m in zip(average.parameters(), model.parameters()):
            a.lerp_(m.detach(), 1 - d)
        for a, m in zip(average.buffers(), model.buffers()):
            a.copy_(m)


class DiffusionModule(WindowModule):
    """Diffusion Policy trained with ``PolicyModule``'s loop. ``self.policy`` is the EMA average (what is
    validated, rolled out, saved and evaluated); ``self.model`` is the network the optimiser trains.

    Args: ``DiffusionPolicy``'s, ``ema`` (False: no averaging), then the optimiser's (AdamW lr 1e-4, weight decay
    1e-6, betas (0.95, 0.999), cosine after 500 warm-up steps, as Diffusion Policy).
    """

    inference_settings = ("scheduler", "inference_steps")  # the reverse process; the network is the same

    def __init__(self, obs_spec: dict[str, list[int]], action_dim: int, obs_steps: int = 2, horizon: int = 16,
                 n_action_steps: int = 8, down_dims: list[int] | None = None, kernel: int = 5, groups: int = 8,
                 step_dim: int = 256, train_steps: int = 100, scheduler: str = "ddpm", inference_steps: int = 100,
                 image_backbone: str = "resnet18", pretrained: bool = False, norm: str = "group",
                 image_features: int = 64, windows_per_batch: int = 256, pad_after: int | None = -1, ema: bool = True,
                 lr: float = 1e-4,
                 weight_decay: float = 1e-6, betas: tuple[float, float] = (0.95, 0.999), warmup_steps: int = 500,
                 schedule_steps: int | None = None, min_lr_ratio: float = 0.0,
                 cached_features: list[str] | None = None) -> None:
        if cached_features:
            raise ValueError("DiffusionModule: cached camera features are not supported")
        model = DiffusionPolicy(obs_spec, action_dim, obs_steps, horizon, n_action_steps, down_dims, kernel, groups,
                                step_dim, train_steps, scheduler, inference_steps, image_backbone, pretrained, norm,
                                image_features, windows_per_batch, pad_after)
        super().__init__(copy.deepcopy(model).requires_grad_(False) if ema else model, lr=lr, weight_decay=weight_decay,
                         betas=betas, warmup_steps=warmup_steps, schedule_steps=schedule_steps, min_lr_ratio=min_lr_ratio)
        self.model = model if ema else self.policy
        self.ema = EMA() if ema else None
        self.save_hyperparameters()

    @property
    def trained(self) -> nn.Module:
        return self.model

    def setup(self, stage: str) -> None:
        super().setup(stage)
        if self.model is not self.policy and not bool(self.model.normalizer.initialized):
            self.model.normalizer.load_state_dict(self.policy.normalizer.state_dict())

    def model_step(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor, None, None, None]:
        if self.training:  # training (and EWC's Fisher): the trained model, fresh noise
            return self.model.loss(batch)
        # validation / test: the averaged weights, with noise fixed by the batch (the same every epoch)
        g = torch.Generator(device=batch[ACTION].device).manual_seed(int(batch["index"][0]) + 1)
        return self.policy.loss(batch, generator=g)

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self.ema is not None:
            self.ema.update(self.policy, self.model, self.global_step)
