"""The Markovian state of the art MTIL is compared with, trained in the same harness: ACT and Diffusion Policy.

``MODULES`` names every LightningModule a checkpoint may have been written by (``mtil.module.MODULE_KEY``);
``module_class`` picks one from that list only, so a checkpoint can never name code to import.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from mtil.baselines.act import ACTModule, ACTPolicy
from mtil.baselines.diffusion import DiffusionModule, DiffusionPolicy
from mtil.checkpoints import SAFE_CLASSES
from mtil.module import MODULE_KEY, MTILModule, PolicyModule
from mtil.nn.pretrained import skip_pretrained

MODULES: dict[str, type[PolicyModule]] = {
    "mtil.module.MTILModule": MTILModule,
    "mtil.baselines.act.ACTModule": ACTModule,
    "mtil.baselines.diffusion.DiffusionModule": DiffusionModule,
}


def module_class(checkpoint: dict[str, Any], where: str = "checkpoint") -> type[PolicyModule]:
    """The module class that wrote ``checkpoint`` (older checkpoints, without the entry: ``MTILModule``)."""
    name = checkpoint.get(MODULE_KEY, "mtil.module.MTILModule")
    if name not in MODULES:
        raise ValueError(f"{where}: written by {name!r}, which is not one of the project's modules {sorted(MODULES)}")
    return MODULES[name]


def load_module(path: str | Path, checkpoint: dict[str, Any], map_location: Any = "cpu",
                settings: Mapping[str, Any] | None = None) -> PolicyModule:
    """The module saved in the checkpoint file ``path`` (``checkpoint``: that file as ``load_checkpoint`` read it),
    loaded with ``weights_only=True`` and without fetching pretrained backbone weights (the state dict holds them).
    ``settings`` replace some of the class's ``inference_settings`` (e.g. Diffusion Policy's sampler); any other
    name is refused, since the weights were trained for the rest."""
    cls = module_class(checkpoint, str(path))
    settings = dict(settings or {})
    unknown = sorted(set(settings) - set(cls.inference_settings))
    if unknown:
        has = ", ".join(cls.inference_settings) or "none"
        raise ValueError(f"{path}: not an inference setting of {cls.__name__}: {', '.join(map(repr, unknown))} (it has: {has})")
    with torch.serialization.safe_globals(SAFE_CLASSES), skip_pretrained():
        try:
            return cls.load_from_checkpoint(path, map_location=map_location, weights_only=True, **settings)
        except (TypeError, ValueError) as e:
            if not settings:
                raise
            raise ValueError(f"{path} with {settings}: {e}") from e


__all__ = ["ACTModule", "ACTPolicy", "DiffusionModule", "DiffusionPolicy", "MODULES", "load_module", "module_class"]
