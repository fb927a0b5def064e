"""Expert demonstrations of the temporally ambiguous memory tasks (``mtil.envs.memory``), generated on first use."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Literal

from datamodules.episodes import EpisodeDataModule, list_episodes
from datamodules.generate import generate_memory
from mtil.envs.memory import MemoryTaskEnv


class MemoryDataModule(EpisodeDataModule):
    """``num_episodes`` scripted demonstrations of one memory task, stored as episode files in ``data_dir``.

    Generation is resumable (missing episodes only) and refuses a directory made with other task settings.
    Episode i uses seed ``gen_seed + i``; rollouts draw large random seeds (``mtil.rollout.episode_seeds``).

    Args:
        task, n_targets, cue_steps, delay, dwell, obs_noise: see ``MemoryTaskEnv``.
        num_episodes: demonstrations to generate.
        gen_seed: seed of the first demonstration.
        Other arguments: see ``EpisodeDataModule``.
    """

    def __init__(
        self,
        data_dir: str = "data/memory_cue",
        task: Literal["cue", "sequence"] = "cue",
        n_targets: int = 3,
        cue_steps: int = 3,
        delay: int = 20,
        dwell: int = 4,
        obs_noise: float = 0.0,
        num_episodes: int = 200,
        gen_seed: int = 0,
        batch_size: int = 16,
        val_fraction: float = 0.1,
        split_seed: int = 0,
        num_workers: int = 0,
        bucket: bool = True,
        augment_noise: float = 0.0,
    ) -> None:
        super().__init__(data_dir, lowdim_keys=["state"], cameras=[], batch_size=batch_size, val_fraction=val_fraction,
                         split_seed=split_seed, num_workers=num_workers, bucket=bucket, augment_noise=augment_noise)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        self.env_kwargs = dict(task=task, n_targets=n_targets, cue_steps=cue_steps, delay=delay, dwell=dwell, obs_noise=obs_noise)
        self.num_episodes, self.gen_seed = num_episodes, gen_seed
        MemoryTaskEnv(**self.env_kwargs)  # validate the settings now, not after the data loaders start

    def env_factory(self, task: int | None = None) -> Callable[..., MemoryTaskEnv]:
        """A picklable ``(render_mode=None) -> env`` for rollouts (also in worker processes)."""
        return partial(MemoryTaskEnv, **self.env_kwargs)

    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        env = MemoryTaskEnv(**self.env_kwargs)
        return {"state": env.observation_space.shape}, int(env.action_space.shape[0])

    def data_ready(self) -> bool:
        return False  # generation checks the directory's settings and adds only the missing episodes

    def generate(self) -> None:
        generate_memory(self.data_dir, self.env_kwargs, self.num_episodes, self.gen_seed)

    def trajectory_ids(self) -> list:
        files = list_episodes(self.data_dir)[: self.num_episodes]
        if len(files) < self.num_episodes:
            raise FileNotFoundError(f"{self.data_dir}: {len(files)} episodes, expected {self.num_episodes}; run prepare_data")
        return files
