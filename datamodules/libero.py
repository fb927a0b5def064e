"""LIBERO datasets: one task file or a whole suite folder, as a task sequence for the lifelong protocol.

LIBERO's files use Robomimic's demo-group layout (read by the same ``DemoDataset``): ``data`` with attributes
``problem_info`` (JSON, ``language_instruction``), ``env_args`` (JSON, ``bddl_file``), ``bddl_file_name`` and
``macros_image_convention`` (``opengl``: images stored upside down, flipped upright here); per demo
``obs/agentview_rgb``, ``obs/eye_in_hand_rgb`` (T, 128, 128, 3) uint8, ``obs/joint_states`` (7),
``obs/gripper_states`` (2), ``obs/ee_states`` (6), ``actions`` (T, 7). A suite folder holds one
``<task>_demo.hdf5`` per task (50 demonstrations each, 10 tasks per suite).

Rollouts run ``mtil.envs.libero_env.LiberoEnv`` in a worker process of the interpreter that has LIBERO
(``python`` argument, or ``$MTIL_LIBERO_PYTHON``), through ``mtil.envs.remote``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from datamodules.base import TrajectoryDataModule, check_dataset, dataset_stats, split_ids
from datamodules.demos import DemoDataset, demo_names, open_demo_file
from datamodules.multitask import TASK_KEY, Concat, WithTaskCode, tag_tasks

DEFAULT_KEYS = ["agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states"]
SUFFIX = "_demo.hdf5"


class LiberoTask:
    """What one LIBERO file says about its task."""

    def __init__(self, path: Path) -> None:
        self.path = path
        with open_demo_file(path) as f:
            if "data" not in f:
                raise KeyError(f"{path}: no 'data' group (not a LIBERO/robomimic file?)")
            attrs = f["data"].attrs
            self.demos = demo_names(f, path)
            if not self.demos:
                raise ValueError(f"{path}: no demos under data/")
            try:
                self.problem = json.loads(attrs["problem_info"]) if "problem_info" in attrs else {}
                self.env_args = json.loads(attrs["env_args"]) if "env_args" in attrs else {}
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: data.attrs problem_info/env_args are not valid JSON ({e})") from e
            bddl = str(attrs.get("bddl_file_name", "") or self.env_args.get("bddl_file", "") or
                       (self.env_args.get("env_kwargs") or {}).get("bddl_file_name", ""))
            convention = attrs.get("macros_image_convention", "opengl")
            self.flip = (convention.decode() if isinstance(convention, bytes) else str(convention)) == "opengl"
            g = f[f"data/{self.demos[0]}"]
            self.shapes = {k: tuple(v.shape[1:]) for k, v in g["obs"].items()}
            self.action_dim = int(g["actions"].shape[-1])
        self.name = Path(bddl).stem if bddl else path.name.removesuffix(SUFFIX).removesuffix(".hdf5")
        self.suite = Path(bddl).parent.name if bddl else path.parent.name
        self.language = str(self.problem.get("language_instruction", self.name.replace("_", " ")))


class LiberoDataModule(TrajectoryDataModule):
    """
    Args:
        path: a LIBERO HDF5 file (one task) or a folder of ``*_demo.hdf5`` files (a suite).
        tasks: file names (without ``_demo.hdf5``) in the order to use; default: all, sorted by name.
        task_index: serve only this task (the lifelong protocol sets it); None: all tasks together.
        obs_keys: observation keys (images ``agentview_rgb``, ``eye_in_hand_rgb``; vectors ``joint_states``,
            ``gripper_states``, ``ee_states``, ...).
        task_embedding: ``learned`` adds the one-hot ``task`` observation that the encoder maps to a learned
            embedding (needed with several tasks); ``text`` adds instead a fixed embedding of the task's language
            instruction by the local ``text_encoder``; ``none`` leaves it out.
        text_encoder: a local Hugging Face model directory (e.g. a downloaded ``bert-base-cased``, as LIBERO
            uses) for ``task_embedding: text``; read with ``local_files_only``, so nothing is downloaded.
        suite: LIBERO benchmark name for rollouts (default: the folder of the task's BDDL file, e.g. ``libero_10``).
        val_fraction, split_seed: a seeded split by demo within each task.
        batch_size, num_workers, bucket, augment_noise: as in the other data modules.
        python: interpreter with the LIBERO simulator for rollouts (default: $MTIL_LIBERO_PYTHON, else this one).
        horizon, settle_steps: LIBERO's step limit and settling steps.
    """

    def __init__(self, path: str = "data/libero/libero_10", tasks: list[str] | None = None, task_index: int | None = None,
                 obs_keys: list[str] | None = None, task_embedding: Literal["learned", "text", "none"] = "learned",
                 text_encoder: str | None = None, suite: str | None = None, val_fraction: float = 0.1, split_seed: int = 0, batch_size: int = 16,
                 num_workers: int = 0, bucket: bool = True, python: str | None = None, horizon: int = 600,
                 settle_steps: int = 5, augment_noise: float = 0.0) -> None:
        super().__init__(list(obs_keys or DEFAULT_KEYS), None, batch_size, val_fraction, split_seed, num_workers, bucket,
                         augment_noise)
        self.save_hyperparameters(logger=False)  # logged as data.* by the run metadata; merged with the model's they could clash (e.g. horizon)
        if task_embedding not in ("learned", "text", "none"):
            raise ValueError(f"task_embedding must be 'learned', 'text' or 'none', got {task_embedding!r}")
        if task_embedding == "text" and not (text_encoder and Path(text_encoder).is_dir()):
            raise (FileNotFoundError(f"text_encoder {text_encoder!r} is not a local model directory") if text_encoder
                   else ValueError("task_embedding: text needs text_encoder (a local model directory)"))
        self.path, self.task_embedding, self.text_encoder = Path(path), task_embedding, text_encoder
        self.suite, self.python, self.horizon, self.settle_steps = suite, python, horizon, settle_steps
        self.files = self._files(tasks)
        self._tasks: list[LiberoTask | None] = [None] * len(self.files)
        self._check_keys(0)  # the first file now (fail fast); the others when they are read
        if task_index is not None:
            self.select_task(task_index)
        self._codes: np.ndarray | None = None
        self._splits: list[tuple[list[str], list[str]]] | None = None

    def _files(self, tasks: list[str] | None) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        if not self.path.is_dir():
            raise FileNotFoundError(f"LIBERO data {str(self.path)!r} does not exist (a *{SUFFIX} file or a suite folder)")
        found = {p.name.removesuffix(SUFFIX): p for p in sorted(self.path.glob(f"*{SUFFIX}"))}
        if not found:
            raise FileNotFoundError(f"{self.path}: no *{SUFFIX} files")
        if tasks is None:
            return list(found.values())
        missing = [t for t in tasks if t not in found]
        if missing:
            raise KeyError(f"{self.path}: no file for task(s) {missing} (have: {sorted(found)})")
        return [found[t] for t in tasks]

    def task(self, i: int) -> LiberoTask:
        """What file i says about its task (read on first use)."""
        if self._tasks[i] is None:
            self._tasks[i] = LiberoTask(self.files[i])
        return self._tasks[i]

    @property
    def tasks(self) -> list[LiberoTask]:
        return [self.task(i) for i in range(len(self.files))]

    def _check_keys(self, i: int) -> None:
        t, first = self.task(i), self.task(0)
        for k in self.obs_keys:
            if k not in t.shapes:
                raise KeyError(f"{t.path}: observation key {k!r} not in the demos (have: {sorted(t.shapes)})")
        if any(t.shapes[k] != first.shapes[k] for k in self.obs_keys) or t.action_dim != first.action_dim:
            raise ValueError(f"{t.path}: observation shapes or action dim differ from {first.path}")

    @property
    def codes(self) -> np.ndarray | None:
        """(K, D) per-task vectors: one-hot codes, or the instructions' text embeddings (None: no task code)."""
        if self.task_embedding == "none":
            return None
        if self._codes is None:
            self._codes = (np.eye(self.num_tasks, dtype=np.float32) if self.task_embedding == "learned"
                           else embed_instructions([t.language for t in self.tasks], self.text_encoder))
        return self._codes

    # ------------------------------------------------------------------------------------------ what it serves
    @property
    def num_tasks(self) -> int:
        return len(self.files)

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def describe_source(self) -> str:
        return str(self.path)

    def stored_shapes(self) -> tuple[dict[str, tuple[int, ...]], int]:
        return self.task(0).shapes, self.task(0).action_dim

    def extra_spec(self) -> dict[str, list[int]]:
        return {TASK_KEY: [int(self.codes.shape[1])]} if self.codes is not None else {}

    def env_hint(self) -> str:
        python = self.python or os.environ.get("MTIL_LIBERO_PYTHON")
        return ("LIBERO's simulator runs in the interpreter named by data.init_args.python or $MTIL_LIBERO_PYTHON "
                f"(now: {python or 'unset, so this interpreter'}); point it at a Python that has LIBERO installed")

    def env_factory(self, task: int | None = None) -> Callable[..., Any]:
        from mtil.envs import libero_env
        from mtil.envs.remote import RemoteEnvFactory

        k = self.task_index if task is None else task
        k = 0 if k is None else k
        t = self.task(k)
        python = self.python or os.environ.get("MTIL_LIBERO_PYTHON")
        factory = RemoteEnvFactory(
            f"{Path(libero_env.__file__).resolve()}:LiberoEnv",
            {"suite": self.suite or t.suite, "task": t.name, "obs_keys": self.obs_keys,
             "camera_size": int(t.shapes.get("agentview_rgb", (128,))[0]), "settle_steps": self.settle_steps,
             "horizon": self.horizon},
            python=python, env={"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
        )
        return WithTaskCode(factory, self.codes[k]) if self.codes is not None else factory

    # ------------------------------------------------------------------------------------------- lifecycle
    def _task_splits(self) -> list[tuple[DemoDataset, DemoDataset]]:
        """Per task, (train, val) demo datasets: a seeded split by demo within each task."""
        if self._splits is None:
            for i in range(self.num_tasks):
                self._check_keys(i)
            self._splits = [split_ids(t.demos, self.val_fraction, self.split_seed * 1009 + i) for i, t in enumerate(self.tasks)]
        make = lambda i, demos: DemoDataset(self.files[i], demos, self.obs_keys, flip_images=self.task(i).flip)  # noqa: E731
        return [(make(i, a), make(i, b)) for i, (a, b) in enumerate(self._splits)]

    def setup(self, stage: str | None = None) -> None:
        splits = self._task_splits()
        codes = None if self.codes is None else list(self.codes)
        if self.stats is None:  # over every task's training demos, so that they stay fixed across a lifelong run
            every = tag_tasks(splits, range(self.num_tasks), codes)[0] if codes is not None else Concat([a for a, _ in splits])
            self.stats = dataset_stats(every)
            for _, val in splits:
                check_dataset(val)
        if self.train_set is None:
            chosen = range(self.num_tasks) if self.task_index is None else [self.task_index]
            if codes is not None:
                self.train_set, self.val_set = tag_tasks(splits, chosen, codes)
            else:
                self.train_set, self.val_set = Concat([splits[i][0] for i in chosen]), Concat([splits[i][1] for i in chosen])


def embed_instructions(instructions: list[str], model_dir: str | None) -> np.ndarray:
    """(K, D) embeddings of the instructions by a local Hugging Face encoder: its pooled output where it has
    one (BERT, as LIBERO's ``bert`` task embedding), else the mean of the last hidden states."""
    try:
        from transformers import AutoModel, AutoTokenizer
    except ImportError as e:
        raise ImportError("task_embedding: text needs the transformers package (pip install -e '.[text]')") from e
    if not model_dir or not Path(model_dir).is_dir():
        raise FileNotFoundError(f"text_encoder {model_dir!r} is not a local model directory")
    tokenizer = AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    model = AutoModel.from_pretrained(model_dir, local_files_only=True).eval()
    with torch.no_grad():
        tokens = tokenizer(instructions, padding=True, return_tensors="pt")
        out = model(**tokens)
        pooled = getattr(out, "pooler_output", None)
        if pooled is None:
            mask = tokens["attention_mask"].unsqueeze(-1).float()
            pooled = (out.last_hidden_state * mask).sum(1) / mask.sum(1)
    return pooled.float().numpy()
