"""Robomimic HDF5 datasets (the demo-group layout of ``datamodules.demos``), or files generated here.

Files of robosuite 1.4 and 1.5 differ only in the controller config inside ``env_kwargs``, which
``mtil.envs.robosuite_env`` converts.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from datamodules.base import TrajectoryDataModule
from datamodules.demos import DemoDataset, demo_names, demo_shapes, filter_demos, open_demo_file, read_env_args
from datamodules.generate import GENERATED_SHAPES, OBJECT_DIM, default_env_args, generate_robomimic
from datamodules.generate import ROBOMIMIC_LOWDIM as LOWDIM_KEYS


class RobomimicDataModule(TrajectoryDataModule):
    """Any Robomimic HDF5 file, or one generated here (``generate_task``) when ``path`` is missing.

    Args:
        path: the HDF5 file.
        obs_keys: observation keys (low-dim like ``robot0_eef_pos``, ``object``; images like ``agentview_image``).
        train_filter, valid_filter: ``mask/<filter>`` demo lists; when absent, a seeded split by demo.
        val_fraction, split_seed: the fallback split.
        generate_task, generate_episodes, generate_images: scripted generation when ``path`` does not exist
            (``Lift``, ``PickPlaceCan`` or ``NutAssemblySquare``).
        generate_action_noise: DART-style noise on the executed actions of that generation (see
            ``datamodules.generate.generate_robomimic``).
        generate_fast_render: that generation's camera frames without shadows and reflections (kept in the
            file's ``env_args``, which rollouts follow).
        generate_workers: processes that generation simulates in (the same file as with one).
        horizon: rollout step limit (None: Robomimic's for the task).
        bucket: group demos of similar length into batches (less padding).
        augment_noise: training-time observation noise (see ``TrajectoryDataModule``).
    """

    def __init__(
        self,
        path: str = "data/robomimic/lift/low_dim.hdf5",
        obs_keys: list[str] | None = None,
        train_filter: str | None = "train",
        valid_filter: str | None = "valid",
        val_fraction: float = 0.1,
        split_seed: int = 0,
        batch_size: int = 16,
        num_workers: int = 0,
        generate_task: str | None = None,
        generate_episodes: int = 200,
        generate_images: bool = False,
        horizon: int | None = None,
        bucket: bool = True,
        augment_noise: float = 0.0,
        generate_action_noise: float = 0.0,
        generate_fast_render: bool = False,
        generate_workers: int = 1,
    ) -> None:
        super().__init__(list(obs_keys or LOWDIM_KEYS), None, batch_size, val_fraction, split_seed, num_workers, bucket,
                         augment_noise)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        self.path = Path(path)
        self.train_filter, self.valid_filter = train_filter, valid_filter
        self.generate_task, self.generate_episodes, self.generate_images = generate_task, generate_episodes, generate_images
        self.horizon = horizon
        self.generate_action_noise = generate_action_noise
        self.generate_fast_render, self.generate_workers = generate_fast_render, generate_workers

    def describe_source(self) -> str:
        return str(self.path)

    def data_ready(self) -> bool:
        return self.path.exists() or not self.generate_task

    def generate(self) -> None:
        print(f"{self.path} does not exist: generating {self.generate_episodes} scripted {self.generate_task} demonstrations ...")
        generate_robomimic(self.generate_task, self.generate_episodes, self.path, images=self.generate_images,
                           action_noise=self.generate_action_noise, fast_render=self.generate_fast_render,
                           workers=self.generate_workers)

    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        """From the file, or, before generation, from the generator."""
        if not self.path.exists() and self.generate_task:
            if self.generate_task not in OBJECT_DIM:
                raise ValueError(f"generate_task must be one of {sorted(OBJECT_DIM)}, got {self.generate_task!r}")
            return {**GENERATED_SHAPES, "object": (OBJECT_DIM[self.generate_task],)}, 7
        return demo_shapes(self.path)

    @property
    def env_args(self) -> dict[str, Any]:
        if not self.path.exists() and self.generate_task:
            return default_env_args(self.generate_task, bool(self.cameras), self.generate_fast_render)
        return read_env_args(self.path)

    def trajectory_ids(self) -> list[str]:
        with open_demo_file(self.path) as f:
            return demo_names(f, self.path)

    def filter_split(self) -> tuple[list[str], list[str]] | None:
        train = filter_demos(self.path, self.train_filter, "data.init_args.train_filter")
        if train is None:
            return None
        return train, filter_demos(self.path, self.valid_filter, "data.init_args.valid_filter") or []

    def make_dataset(self, ids: list[str], train: bool) -> DemoDataset:
        return DemoDataset(self.path, ids, self.obs_keys)

    def env_hint(self) -> str:
        return (f"robosuite builds it from the env_args stored in {self.path} (env_name "
                f"{self.env_args.get('env_name')!r}); robosuite must know that environment")

    def env_factory(self, task: int | None = None) -> Callable[..., Any]:
        from mtil.envs.robosuite_env import RobosuiteEnv

        return partial(RobosuiteEnv, self.env_args, tuple(self.obs_keys), self.horizon)
