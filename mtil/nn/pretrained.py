"""Pretrained image-backbone weights without surprises: from a local file or cache, or a fast, clear failure.

timm fetches weights from the Hugging Face hub (or a URL) and, offline, retries for minutes before a long
traceback. Here a timm backbone's weights come from, in order:

1. ``weights``: a state-dict file (``.safetensors``, ``.pth``, ``.pt``, ``.bin``) or a folder holding one — a
   model folder, a Hugging Face hub cache (``models--timm--resnet18.a1_in1k/snapshots/<rev>/model.safetensors``)
   or a copy of one; its keys and shapes are checked against the model (the classifier head aside) and every
   mismatch is named;
2. with ``pretrained`` and no ``weights``: the local caches timm itself would use (the Hugging Face hub cache,
   ``$HF_HOME``/``$HF_HUB_CACHE``, and torch hub's ``checkpoints/``), read without the network;
3. else the hub, if it answers within a few seconds (and ``HF_HUB_OFFLINE`` is not set); if it does not, a
   ``PretrainedWeightsUnavailable`` naming the model, where it looked and the ways forward.

``skip_pretrained()`` turns all of this off while a model is rebuilt from one of this project's checkpoints,
whose state dict holds the trained weights anyway (so evaluating needs neither the file nor the network).
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

import torch
from torch import nn

WEIGHT_SUFFIXES = (".safetensors", ".pth", ".pt", ".bin")
PROBE_TIMEOUT_S = 3.0
_SKIP = {"on": False}


class PretrainedWeightsUnavailable(RuntimeError):
    """Pretrained weights were asked for and are neither local nor reachable."""


@contextlib.contextmanager
def skip_pretrained() -> Iterator[None]:
    """Build backbones without loading pretrained weights (a checkpoint's state dict will replace them)."""
    before = _SKIP["on"]
    _SKIP["on"] = True
    try:
        yield
    finally:
        _SKIP["on"] = before


def skipping() -> bool:
    return _SKIP["on"]


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A weights file as a flat {name: tensor}; pickled files are read with ``weights_only=True``."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        sd = load_file(str(path))
    else:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch raises many types for a bad or unsafe file
            raise ValueError(f"encoder weights {path}: not a readable weights-only state dict ({type(e).__name__}: "
                             f"{str(e).splitlines()[0][:200] if str(e) else ''})") from e
        for key in ("state_dict", "model", "module"):  # common wrappers around the state dict
            if isinstance(sd, dict) and isinstance(sd.get(key), dict):
                sd = sd[key]
                break
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"encoder weights {path}: expected a state dict of tensors, found {type(sd).__name__}")
    return dict(sd)


def weights_file(source: Path, hf_hub_id: str | None = None) -> Path:
    """The weights file ``source`` names: itself, or the one inside a folder (in a hub cache, the snapshot of
    ``hf_hub_id`` when there are several models; safetensors preferred)."""
    if source.is_file():
        return source
    if not source.is_dir():
        raise FileNotFoundError(f"encoder weights {source}: no such file or folder")
    roots = [source]
    if hf_hub_id and (source / f"models--{hf_hub_id.replace('/', '--')}").is_dir():
        roots = [source / f"models--{hf_hub_id.replace('/', '--')}"]
    found = sorted((p for root in roots for p in root.rglob("*") if p.suffix in WEIGHT_SUFFIXES and p.is_file()),
                   key=lambda p: (WEIGHT_SUFFIXES.index(p.suffix), len(p.parts), str(p)))
    if not found:
        raise FileNotFoundError(f"encoder weights {source}: no {'/'.join(WEIGHT_SUFFIXES)} file in this folder")
    return found[0]


def check_and_load(net: nn.Module, sd: dict[str, torch.Tensor], where: str, classifier: str | None) -> None:
    """Load ``sd`` into ``net`` after checking that every key and shape matches (the classifier head, which the
    encoder drops, aside); otherwise a ValueError naming the tensors that differ."""
    if classifier:
        sd = {k: v for k, v in sd.items() if not (k == classifier or k.startswith(classifier + "."))}
    want = net.state_dict()
    missing = [k for k in want if k not in sd]
    extra = [k for k in sd if k not in want]
    shapes = [f"{k}: file {tuple(sd[k].shape)} vs model {tuple(want[k].shape)}" for k in want
              if k in sd and sd[k].shape != want[k].shape]
    if missing or extra or shapes:
        parts = []
        if shapes:
            parts.append(f"{len(shapes)} with other shapes ({'; '.join(shapes[:4])}{'; ...' if len(shapes) > 4 else ''})")
        if missing:
            parts.append(f"{len(missing)} missing ({', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''})")
        if extra:
            parts.append(f"{len(extra)} unexpected ({', '.join(extra[:4])}{', ...' if len(extra) > 4 else ''})")
        raise ValueError(f"encoder weights {where} do not fit the model: {'; '.join(parts)}")
    net.load_state_dict(sd, strict=True)


def cached_weights(pretrained_cfg: dict) -> tuple[Path | None, list[str]]:
    """The local copy timm would use for these weights, if any, and the places looked in."""
    looked: list[str] = []
    hf_id = pretrained_cfg.get("hf_hub_id")
    if hf_id:
        from huggingface_hub import constants, try_to_load_from_cache

        looked.append(f"{constants.HF_HUB_CACHE} ({hf_id})")
        names = [pretrained_cfg["hf_hub_filename"]] if pretrained_cfg.get("hf_hub_filename") else ["model.safetensors", "pytorch_model.bin"]
        for name in names:
            hit = try_to_load_from_cache(hf_id, name)
            if isinstance(hit, str) and Path(hit).is_file():
                return Path(hit), looked
    url = pretrained_cfg.get("url")
    if url:
        path = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(urlparse(url).path)
        looked.append(str(path))
        if path.is_file():
            return path, looked
    return None, looked


def hub_reachable(timeout: float = PROBE_TIMEOUT_S) -> bool:
    """Whether the Hugging Face endpoint accepts a connection within ``timeout`` (never when HF_HUB_OFFLINE)."""
    if os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes"):
        return False
    from huggingface_hub import constants

    parsed = urlparse(constants.ENDPOINT)
    try:
        with socket.create_connection((parsed.hostname or "huggingface.co", parsed.port or 443), timeout=timeout):
            return True
    except OSError:
        return False


def load_pretrained(net: nn.Module, model_name: str, weights: str | None, pretrained: bool) -> str:
    """Give a timm backbone built with ``pretrained=False`` its weights as the module docstring says; returns
    where they came from ('' when none were asked for, or while ``skip_pretrained``)."""
    if skipping() or not (weights or pretrained):
        return ""
    cfg = dict(getattr(net, "pretrained_cfg", {}) or {})
    classifier = cfg.get("classifier")
    if weights:
        path = weights_file(Path(weights).expanduser(), cfg.get("hf_hub_id"))
        check_and_load(net, read_state_dict(path), str(path), classifier)
        return str(path)
    local, looked = cached_weights(cfg)
    if local is not None:
        check_and_load(net, read_state_dict(local), str(local), classifier)
        return str(local)
    t0 = time.monotonic()
    if not hub_reachable():
        raise PretrainedWeightsUnavailable(
            f"image backbone {model_name!r}: pretrained weights ({cfg.get('hf_hub_id') or cfg.get('url') or 'timm'}) are not "
            f"on this machine (looked in {'; '.join(looked) or 'no cache: timm names no source'}) and the hub cannot be "
            f"reached (checked in {time.monotonic() - t0:.1f} s{', HF_HUB_OFFLINE is set' if os.environ.get('HF_HUB_OFFLINE') else ''}). "
            "Give --model.encoder.weights PATH (a state-dict file, or a folder in the Hugging Face hub-cache layout "
            "copied from a machine that has it), or --model.encoder.pretrained false to train it from scratch."
        )
    return ""  # reachable: the caller lets timm download as usual
