"""The best policy of a run as an MLflow model: weights and hyper-parameters only, loadable in one line.

A fit that logs models (the logger's ``log_model``, on by default) ends by logging its best checkpoint (minimum
``val/loss``) as an MLflow *logged model* named ``policy``: the experiment's Models tab lists it with its
``best/val_loss``, and the run's tag ``best_model`` holds its URI. With ``registered_model_name`` set on the logger,
each fit also adds a version of that registered model (the Model registry page).

The model is a folder: ``MLmodel`` (flavor ``mtil``) and ``policy.ckpt``, the checkpoint without optimizer, loop
or callback state, loaded with ``weights_only=True`` like every checkpoint here::

    from mtil.models import load_policy
    policy = load_policy("models:/m-0123...")          # or "models:/<registered name>/<version>", a run id, a file

and ``python -m mtil evaluate --ckpt_path models:/m-0123...`` rolls it out.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mtil.checkpoints import load_checkpoint, resolve_ckpt_path
from mtil.files import write_torch

FLAVOR = "mtil"
POLICY_FILE = "policy.ckpt"
MODEL_NAME = "policy"
# what a policy needs from a Lightning checkpoint; the rest (optimizer, schedulers, loops, callbacks) is training state
KEPT = ("state_dict", "hyper_parameters", "datamodule_hyper_parameters", "epoch", "global_step",
        "pytorch-lightning_version", "mtil_module", "mtil_mlflow")


def write_model_dir(ckpt: dict[str, Any], out: Path) -> Path:
    """An MLflow model folder for a loaded checkpoint: ``MLmodel`` + ``policy.ckpt`` (the checkpoint without its
    training state, written atomically)."""
    from mlflow.models import Model

    import mtil

    out.mkdir(parents=True, exist_ok=True)
    write_torch(out / POLICY_FILE, {k: ckpt[k] for k in KEPT if k in ckpt})
    model = Model()
    model.add_flavor(FLAVOR, policy=POLICY_FILE, module=ckpt.get("mtil_module", "mtil.module.MTILModule"),
                     epoch=int(ckpt.get("epoch", -1)), global_step=int(ckpt.get("global_step", -1)),
                     mtil_version=mtil.__version__, loader="mtil.models.load_policy")
    model.save(str(out / "MLmodel"))
    return out


def logged_policy_model(client: Any, run_id: str, ckpt_path: str | Path) -> str | None:
    """The URI of the run's ``policy`` model when it is already ``ckpt_path`` (a resume that did not change the
    best checkpoint logs neither a second model nor a second ``best/val_loss``), else None."""
    uri = client.get_run(run_id).data.tags.get("best_model")
    if not uri:
        return None
    try:
        model = client.get_logged_model(uri.removeprefix("models:/"))
    except Exception:  # noqa: BLE001 - deleted, or a store without logged models: log it again
        return None
    same = model.params.get("checkpoint") == Path(ckpt_path).name and str(model.status).endswith("READY")
    return uri if same else None


def log_policy_model(client: Any, experiment_id: str, run_id: str, ckpt_path: str | Path, val_loss: float | None,
                     step: int, registered_model_name: str | None = None) -> str:
    """Log ``ckpt_path`` as the run's ``policy`` model (READY only once its files are stored); register a version
    of ``registered_model_name`` when given. The model's URI, ``models:/<id>``."""
    ckpt = load_checkpoint(ckpt_path)
    params = {"checkpoint": Path(ckpt_path).name, "module": str(ckpt.get("mtil_module", "mtil.module.MTILModule")),
              "epoch": str(ckpt.get("epoch", "")), "global_step": str(ckpt.get("global_step", ""))}
    logged = client.create_logged_model(experiment_id, name=MODEL_NAME, source_run_id=run_id, params=params,
                                        model_type="mtil-policy")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            client.log_model_artifacts(logged.model_id, str(write_model_dir(ckpt, Path(tmp) / "model")))
        if val_loss is not None:
            client.log_metric(run_id, "best/val_loss", float(val_loss), step=step, model_id=logged.model_id)
        client.finalize_logged_model(logged.model_id, "READY")
        from mlflow.entities import LoggedModelOutput

        client.log_outputs(run_id, [LoggedModelOutput(logged.model_id, step)])  # the run page's "Logged models"
    except BaseException:
        client.finalize_logged_model(logged.model_id, "FAILED")
        raise
    uri = f"models:/{logged.model_id}"
    client.set_tag(run_id, "best_model", uri)
    if registered_model_name:
        try:
            client.get_registered_model(registered_model_name)
        except Exception:  # noqa: BLE001 - MLflow raises RESOURCE_DOES_NOT_EXIST as a generic exception
            client.create_registered_model(registered_model_name, description="MTIL policies (python -m mtil fit)")
        version = client.create_model_version(registered_model_name, source=uri, run_id=run_id, model_id=logged.model_id)
        client.set_tag(run_id, "registered_model", f"models:/{registered_model_name}/{version.version}")
    return uri


def load_policy(source: str | Path, map_location: str | torch.device = "cpu", **settings: Any) -> nn.Module:
    """The policy (in eval mode) of a checkpoint file, a model folder, ``models:/...``, ``runs:/...`` or an MLflow
    run id (its last checkpoint). Only weights and plain data are read (``weights_only=True``). ``settings``: the
    module's inference settings to change, e.g. ``scheduler="ddpm", inference_steps=100`` for Diffusion Policy."""
    from mtil.baselines import load_module

    with tempfile.TemporaryDirectory() as tmp:  # what is fetched from MLflow is read and let go
        path = resolve_ckpt_path(str(source), tmp)
        module = load_module(path, load_checkpoint(path), map_location, settings)
    return module.policy.eval()
