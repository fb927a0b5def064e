"""ACT's simulated ALOHA episodes (and the paper's sequential insertion, ``mtil.envs.aloha_sequential``): generated
here when missing, or any directory ACT's own scripts wrote.

Observation modes: ``images`` (qpos + cameras, the paper's setup) and ``lowdim`` (qpos + env_state, the object
pose(s), for CPU training). Generation writes ACT's layout exactly (see ``datamodules.episodes``) plus, unless
disabled, ``/observations/env_state``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from functools import partial
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from datamodules.episodes import EpisodeDataModule, episode_info, list_episodes
from datamodules.generate import check_script_version, generate_act_episodes
from mtil.batch import OBS


def random_shift(frames: torch.Tensor, pad: int = 8) -> torch.Tensor:
    """DrQ-style augmentation of a batch of camera frames (B, T, 3, H, W): each trajectory padded by ``pad``
    pixels (edge) and cropped back at one random offset, the same for all its steps, drawn from torch's global
    generator on the frames' device."""
    b, t, c, h, w = frames.shape
    padded = torch.nn.functional.pad(frames.flatten(0, 1).float(), (pad,) * 4, mode="replicate").view(b, t, c, h + 2 * pad, w + 2 * pad)
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), device=frames.device).tolist()
    out = torch.stack([padded[i, :, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offsets)])
    return out.round().to(frames.dtype) if not frames.is_floating_point() else out


class ACTDataModule(EpisodeDataModule):
    """
    Args:
        data_dir: directory of ``episode_{i}.hdf5`` (ours or ACT's); generated there when it holds fewer than
            ``num_episodes`` and ``generate`` is true.
        task: ``sim_transfer_cube``, ``sim_insertion`` or ``sim_sequential_insertion`` (for generation and rollouts).
        obs_mode: ``images`` (qpos + ``cameras``) or ``lowdim`` (qpos + env_state).
        cameras: cameras to train on (ACT uses ``top``).
        image_size: (H, W) to resize frames to for training and rollouts; None keeps the stored size.
        augment: random-shift augmentation of the camera frames in training.
        num_episodes, generate, gen_height, gen_width, gen_seed, compression: scripted generation (image datasets
            gzip-compressed by default; null: uncompressed, as ACT writes them).
        fast_render: render generated frames and rollouts without shadows and multisampling (cheaper; ACT's
            recordings have both, which is the default). The two must agree, so it is one setting.
        gen_roi: [top, left, height, width]: the region of each ``gen_height`` x ``gen_width`` render that is
            stored and observed, in generation and rollouts alike (``AlohaEnv``'s ``roi``); the episodes must have
            been written with the same region (checked). None: whole frames.
        gen_cameras: cameras rendered when generating (default: ``cameras`` in images mode, none in lowdim mode,
            which makes generation ~10x faster).
        cache_features: with a frozen image encoder (``model.encoder.frozen: true``), compute its backbone
            features once per episode (``<data_dir>/feature_cache/``, keyed by a hash of the weights) and train on
            them instead of frames; rollouts still feed frames through the same backbone.
    """

    def __init__(
        self,
        data_dir: str = "data/act/sim_transfer_cube",
        task: Literal["sim_transfer_cube", "sim_insertion", "sim_sequential_insertion"] = "sim_transfer_cube",
        obs_mode: Literal["images", "lowdim"] = "images",
        cameras: list[str] | None = None,
        image_size: tuple[int, int] | None = None,
        augment: bool = False,
        num_episodes: int = 50,
        generate: bool = True,
        gen_height: int = 480,
        gen_width: int = 640,
        gen_seed: int = 0,
        compression: str | None = "gzip",
        gen_cameras: list[str] | None = None,
        cache_features: bool = False,
        fast_render: bool = False,
        gen_roi: list[int] | None = None,
        batch_size: int = 8,
        val_fraction: float = 0.1,
        split_seed: int = 0,
        num_workers: int = 0,
        bucket: bool = True,
    ) -> None:
        if obs_mode not in ("images", "lowdim"):
            raise ValueError(f"obs_mode must be 'images' or 'lowdim', got {obs_mode!r}")
        cams = list(cameras) if cameras is not None else (["top"] if obs_mode == "images" else [])
        keys = ["qpos"] if obs_mode == "images" else ["qpos", "env_state"]
        super().__init__(data_dir, lowdim_keys=keys, cameras=cams if obs_mode == "images" else [], image_size=image_size,
                         batch_size=batch_size, val_fraction=val_fraction, split_seed=split_seed, num_workers=num_workers,
                         bucket=bucket)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        self.task, self.obs_mode, self.shift_frames = task, obs_mode, augment
        self.num_episodes, self.allow_generate, self.gen_seed, self.compression = num_episodes, generate, gen_seed, compression
        self.gen_height, self.gen_width = gen_height, gen_width
        self.gen_cameras = list(gen_cameras) if gen_cameras is not None else (cams if obs_mode == "images" else [])
        if cache_features and augment:
            raise ValueError("cache_features and augment exclude each other (cached features cannot be shifted)")
        self.cache_features = cache_features
        self.fast_render = fast_render
        from mtil.envs.aloha import check_roi

        self.gen_roi = check_roi(gen_roi, gen_height, gen_width)
        self.files_checked = False
        if self.gen_roi is not None and image_size is not None:
            raise ValueError("data.gen_roi and data.image_size exclude each other: choose the region's size with gen_roi")

    @property
    def cached_features(self) -> list[str]:
        return list(self.camera_args) if self.cache_features else []

    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        episodes = list_episodes(self.data_dir) if self.data_dir.is_dir() else []
        if episodes:
            shapes, action_dim = self.file_spec()
            if not self.files_checked:
                for path in episodes:
                    check_script_version(path, self.task)
                if self.obs_mode == "images":
                    self.check_region()
                self.files_checked = True
            if self.obs_mode == "lowdim" and "env_state" not in shapes:
                cams = sorted(k for k, v in shapes.items() if len(v) == 3)
                raise ValueError(
                    f"{self.data_dir}: these episodes have no /observations/env_state (ACT's own recordings do not), "
                    f"so obs_mode: lowdim cannot train on them; they support obs_mode: images (cameras {cams})")
            return shapes, action_dim
        from mtil.envs.aloha import ENV_STATE_DIM

        lowdim = {"qpos": (14,), "qvel": (14,), "env_state": (ENV_STATE_DIM[self.task],)}
        h, w = (self.gen_roi[2], self.gen_roi[3]) if self.gen_roi else (self.gen_height, self.gen_width)
        return {**lowdim, **{c: (h, w, 3) for c in self.gen_cameras}}, 14

    def check_region(self) -> None:
        """The episodes' frames must be the region of the render that ``gen_roi`` asks for (rollouts render it)."""
        first = list_episodes(self.data_dir)[0]
        stored = episode_info(first).get("roi")
        if stored != self.gen_roi:
            raise ValueError(f"{first}: its frames are {'region ' + str(stored) if stored else 'whole renders'}, but "
                             f"data.gen_roi is {self.gen_roi}: set gen_roi to match, or point data_dir at episodes "
                             f"generated with it")

    def _have(self) -> int:
        return len(list_episodes(self.data_dir)) if self.data_dir.is_dir() else 0

    def data_ready(self) -> bool:
        return self._have() >= self.num_episodes

    def generate(self) -> None:
        have = self._have()
        if not self.allow_generate:
            raise FileNotFoundError(f"{self.data_dir}: {have} episodes, expected {self.num_episodes} (generate=false)")
        print(f"{self.data_dir} holds {have} of {self.num_episodes} episodes: generating the rest with the scripted "
              f"{self.task} policy ...")
        stats = generate_act_episodes(self.task, self.num_episodes, self.data_dir, self.gen_cameras, self.gen_height,
                                      self.gen_width, self.compression, seed=self.gen_seed, fast_render=self.fast_render,
                                      roi=self.gen_roi)
        print(f"generated {stats['written']} episodes in {stats['seconds']:.0f} s ({stats['success_rate']:.0%} of replays succeeded)")

    def augment(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The base's noise, then the random shift of every camera when ``augment`` (training batches only)."""
        batch = super().augment(batch)
        if self.shift_frames:
            for cam in self.camera_args:
                batch[OBS][cam] = random_shift(batch[OBS][cam])
        return batch

    def attach_feature_cache(self, encoder: Any, device: torch.device | str = "cpu") -> None:
        """Compute the missing cached features of every camera with ``encoder`` (the policy's own frozen
        ``ObservationEncoder``) and make the datasets serve them instead of frames."""
        assert self.train_set is not None and self.val_set is not None, "setup() first"
        for cam in self.camera_args:
            enc = encoder.images[cam]
            if not enc.cfg.frozen:
                raise ValueError(f"data.cache_features needs a frozen image encoder (model.encoder.frozen: true) for camera {cam!r}")
            digest = hashlib.sha1()
            for t in enc.backbone.state_dict().values():
                digest.update(t.detach().cpu().contiguous().numpy().tobytes())
            h, w = self.obs_spec[cam][1:]
            d = self.data_dir / "feature_cache" / f"{cam}_{enc.cfg.image_backbone}_{h}x{w}_{digest.hexdigest()[:12]}"
            d.mkdir(parents=True, exist_ok=True)
            datasets = [self.train_set, self.val_set]
            todo = [(ds, i) for ds in datasets for i, p in enumerate(ds.files) if not (d / f"{p.stem}.npy").exists()]
            if todo:
                home = next(enc.parameters()).device
                enc.to(device)
                for ds, i in tqdm(todo, desc=f"caching {cam} features", unit="episode"):
                    feats = enc.backbone_features(ds.frames(i, cam).to(device)).cpu().numpy().astype(np.float16)
                    tmp = d / f".{ds.files[i].stem}.tmp{os.getpid()}.npy"
                    np.save(tmp, feats)
                    os.replace(tmp, d / f"{ds.files[i].stem}.npy")
                enc.to(home)
            for ds in datasets:
                ds.feature_dirs[cam] = d

    def env_factory(self) -> Callable[..., Any]:
        from mtil.envs.aloha import AlohaEnv

        if self.gen_roi is not None:  # render as generated, observe the region
            return partial(AlohaEnv, self.task, cameras=tuple(self.camera_args), height=self.gen_height,
                           width=self.gen_width, fast_render=self.fast_render, roi=self.gen_roi)
        spec = self.obs_spec
        h, w = spec[self.camera_args[0]][1:] if self.camera_args else (self.gen_height, self.gen_width)
        return partial(AlohaEnv, self.task, cameras=tuple(self.camera_args), height=int(h), width=int(w),
                       fast_render=self.fast_render)
