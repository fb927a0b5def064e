"""Shared fixtures: tiny configs and a clean working directory per test (the embedded MLflow store lands there)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless simulator rendering, before any MuJoCo import
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT") or 0)  # set in pytest-xdist's workers (-n auto)
_share = max(1, (os.cpu_count() or 1) // _workers) if _workers else None
if _share:
    # Each worker gets its share of the cores, it and the processes it starts (CLI runs, DDP ranks, generation
    # workers): with every worker on torch's default of all cores, OpenMP's threads oversubscribe the machine and a
    # test of a few seconds took minutes (14 s alone, 202 s beside another worker, 2 cores).
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(_share)

import pytest
import torch

REPO = Path(__file__).resolve().parent.parent
if _share:
    torch.set_num_threads(_share)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: a worker per core, at most 4 and one per 4 GB of available memory (the image tests peak at
    ~4 GB each), so a many-core machine with little memory does not run out of it."""
    try:
        avail_gb = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**30
    except (ValueError, OSError):
        avail_gb = 8.0
    return max(1, min(os.cpu_count() or 1, 4, int(avail_gb // 4)))


@pytest.fixture(autouse=True)
def _seed_and_threads() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def store_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One embedded MLflow store, made by the code a fit runs (``prepare_store``), for ``workdir`` to copy: creating
    one runs MLflow's schema migrations, 1-3 s on this machine, in every test that fits otherwise."""
    from mtil.tracking import prepare_store

    db = tmp_path_factory.mktemp("store") / "mlflow.db"
    prepare_store(f"sqlite:///{db}")
    return db


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> Path:
    """The test's own directory as the working directory, holding an empty MLflow store (``./mlflow.db``, the
    default) unless the test is marked ``fresh_store``: then the store is made by the run, as on a user's first."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    if request.node.get_closest_marker("fresh_store") is None:
        shutil.copyfile(request.getfixturevalue("store_template"), tmp_path / "mlflow.db")
    return tmp_path


def tiny_fit_args(data_dir: str = "data/cue", epochs: int = 2, extra: list[str] | None = None) -> list[str]:
    """A seconds-long fit of the memory config through the real CLI."""
    return [
        "fit", "--config", str(REPO / "conf" / "memory.yaml"),
        "--trainer.max_epochs", str(epochs),
        "--trainer.enable_progress_bar", "false",
        "--trainer.enable_model_summary", "false",
        "--trainer.log_every_n_steps", "1",
        "--data.init_args.data_dir", data_dir,
        "--data.init_args.num_episodes", "12",
        "--data.init_args.batch_size", "4",
        "--data.init_args.delay", "4",
        "--model.backbone.d_model", "16",
        "--model.backbone.d_state", "8",
        "--model.backbone.headdim", "8",
        "--model.encoder.lowdim_hidden", "16",
        *(extra or []),
    ]


def mlflow_client():
    import mlflow

    return mlflow.MlflowClient(f"sqlite:///{os.getcwd()}/mlflow.db")
