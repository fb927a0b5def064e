"""Task sequences: several tasks behind one data module, each trajectory tagged with its task.

The task code is a one-hot ``task`` observation (T, K); the encoder's first linear layer turns it into a learned
task embedding (a linear map of a one-hot vector is an embedding table). ``select_task(k)`` narrows the data to
task k (the lifelong protocol, ``mtil.lifelong.protocol``); ``env_factory(task=k)`` gives that task's environment with the
same code added to its observations. Normalisation statistics cover all tasks, so they stay fixed across a
lifelong run.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset

from datamodules.base import TrajectoryDataModule, dataset_stats, instantiate
from mtil.batch import ACTION, INDEX, OBS

TASK_KEY = "task"


def one_hot(task: int, num_tasks: int) -> np.ndarray:
    code = np.zeros(num_tasks, np.float32)
    code[task] = 1.0
    return code


class TaskTagged(Dataset):
    """A trajectory dataset whose items gain the per-step ``task`` observation (the one-hot code, or ``code``);
    indices are offset so that they stay unique across tasks."""

    def __init__(self, base: Dataset, task: int, num_tasks: int, offset: int = 0, code: np.ndarray | None = None) -> None:
        self.base, self.task, self.num_tasks, self.offset = base, task, num_tasks, offset
        self.code = np.asarray(code, np.float32) if code is not None else one_hot(task, num_tasks)

    def __len__(self) -> int:
        return len(self.base)

    def lengths(self) -> list[int]:
        return self.base.lengths()

    def describe(self, i: int) -> str:
        inner = self.base.describe(i) if hasattr(self.base, "describe") else str(i)
        return f"task {self.task}: {inner}"

    def lowdim_arrays(self, i: int) -> dict[str, np.ndarray]:
        arrays = self.base.lowdim_arrays(i)
        return {**arrays, TASK_KEY: np.tile(self.code, (len(arrays["action"]), 1))}

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = self.base[i]
        steps = len(item[ACTION])
        code = torch.from_numpy(self.code).expand(steps, -1).clone()
        return {OBS: {**item[OBS], TASK_KEY: code}, ACTION: item[ACTION], INDEX: self.offset + int(item[INDEX])}


class Concat(ConcatDataset):
    """ConcatDataset that keeps ``lengths()`` (for bucketing) and ``describe``."""

    def lengths(self) -> list[int]:
        return [n for d in self.datasets for n in d.lengths()]

    def _locate(self, i: int) -> tuple[Dataset, int]:
        d = int(np.searchsorted(self.cumulative_sizes, i, side="right"))
        return self.datasets[d], i - (self.cumulative_sizes[d - 1] if d else 0)

    def describe(self, i: int) -> str:
        ds, j = self._locate(i)
        return ds.describe(j)

    def lowdim_arrays(self, i: int) -> dict[str, np.ndarray]:
        ds, j = self._locate(i)
        return ds.lowdim_arrays(j)


def tag_tasks(splits: Sequence[tuple[Dataset, Dataset]], chosen: Sequence[int],
              codes: Sequence[np.ndarray] | None = None) -> tuple[Concat, Concat]:
    """(train, val) over the ``chosen`` tasks of per-task (train, val) datasets, each item tagged with its task's
    code (one-hot unless ``codes``); indices are unique across tasks and splits (task t's trajectories follow
    those of tasks < t, its training ones first)."""
    offsets = np.cumsum([0] + [len(a) + len(b) for a, b in splits]).tolist()
    n = len(splits)
    code = (lambda t: None) if codes is None else (lambda t: codes[t])  # noqa: E731
    train = Concat([TaskTagged(splits[t][0], t, n, offsets[t], code(t)) for t in chosen])
    val = Concat([TaskTagged(splits[t][1], t, n, offsets[t] + len(splits[t][0]), code(t)) for t in chosen])
    return train, val


class TaskCodeWrapper(gym.ObservationWrapper):
    """Adds the task's one-hot code to an environment's observations (a bare array becomes ``{key: array}``)."""

    def __init__(self, env: gym.Env, code: np.ndarray, key: str | None) -> None:
        super().__init__(env)
        self.code, self.key = code, key

    def observation(self, obs: Any) -> dict[str, Any]:
        out = dict(obs) if isinstance(obs, Mapping) else {self.key: obs}
        out[TASK_KEY] = self.code
        return out


class WithTaskCode:
    """Picklable env factory: ``factory(render_mode)`` wrapped in ``TaskCodeWrapper``."""

    def __init__(self, factory: Callable[..., Any], code: np.ndarray, key: str | None = None) -> None:
        self.factory, self.code, self.key = factory, code, key

    def __call__(self, render_mode: str | None = None) -> gym.Env:
        env = self.factory(render_mode=render_mode)
        if not isinstance(env, gym.Env):  # duck-typed environments (e.g. RemoteEnv always is one)
            raise TypeError(f"{type(env).__name__} is not a gymnasium.Env")
        wrapped = TaskCodeWrapper(env, self.code, self.key)
        wrapped.horizon = getattr(env, "horizon", None)  # rollouts read the step limit from here
        return wrapped


class MultiTaskDataModule(TrajectoryDataModule):
    """Data modules as the tasks of one sequence (e.g. memory tasks, Robomimic files).

    Args:
        tasks: the per-task data modules as ``{"class_path", "init_args"}``; they must agree on observation
            keys, shapes and the action dimension. Each splits its own data.
        names: task names (default ``task0``, ``task1``, ...).
        task_index: serve only this task (None: all of them, multi-task training).
        batch_size, num_workers, bucket, split_seed: as in the other data modules.
    """

    def __init__(self, tasks: list[dict[str, Any]], names: list[str] | None = None, task_index: int | None = None,
                 batch_size: int = 16, num_workers: int = 0, bucket: bool = True, split_seed: int = 0) -> None:
        super().__init__(None, None, batch_size, 0.0, split_seed, num_workers, bucket)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        if not tasks:
            raise ValueError("MultiTaskDataModule: no tasks")
        self.modules = [instantiate(spec, f"tasks[{i}]") for i, spec in enumerate(tasks)]
        self.names = list(names) if names else [f"task{i}" for i in range(len(tasks))]
        if len(self.names) != len(tasks):
            raise ValueError(f"MultiTaskDataModule: {len(self.names)} names for {len(tasks)} tasks")
        self.task_index = task_index
        spec0 = self.modules[0].obs_spec
        for i, m in enumerate(self.modules[1:], 1):
            if m.obs_spec != spec0 or m.action_dim != self.modules[0].action_dim:
                raise ValueError(f"MultiTaskDataModule: task {i} ({self.names[i]}) has observations {m.obs_spec} and "
                                 f"action dim {m.action_dim}; task 0 has {spec0} and {self.modules[0].action_dim}")

    @property
    def num_tasks(self) -> int:
        return len(self.modules)

    @property
    def task_names(self) -> list[str]:
        return self.names

    @property
    def obs_spec(self) -> dict[str, list[int]]:
        return {**self.modules[0].obs_spec, TASK_KEY: [self.num_tasks]}

    @property
    def action_dim(self) -> int:
        return self.modules[0].action_dim

    def env_factory(self, task: int | None = None) -> Callable[..., Any] | None:
        task = self.task_index if task is None else task
        task = 0 if task is None else task
        inner = self.modules[task].env_factory()
        if inner is None:
            return None
        keys = [k for k in self.modules[task].obs_spec]
        return WithTaskCode(inner, one_hot(task, self.num_tasks), keys[0] if len(keys) == 1 else None)

    def prepare_data(self) -> None:
        for m in self.modules:
            m.prepare_data()

    def setup(self, stage: str | None = None) -> None:
        for m in self.modules:
            m.setup(stage)
        splits = [(m.train_set, m.val_set) for m in self.modules]
        if self.stats is None:  # over every task, so that they stay fixed across a lifelong run
            self.stats = dataset_stats(tag_tasks(splits, range(self.num_tasks))[0])
        if self.train_set is None:
            chosen = range(self.num_tasks) if self.task_index is None else [self.task_index]
            self.train_set, self.val_set = tag_tasks(splits, chosen)
