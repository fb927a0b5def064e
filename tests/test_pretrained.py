"""Pretrained backbone weights offline: a local file or hub-cache folder, checked; no copy and no network: a fast,
short failure that says what to do."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch

from conftest import REPO
from mtil.cli import cli_main
from mtil.nn.encoders import EncoderConfig, ImageEncoder
from mtil.nn.pretrained import PretrainedWeightsUnavailable, skip_pretrained


@pytest.fixture
def offline(tmp_path, monkeypatch):
    """No network (the hub's address refuses connections) and empty caches."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf_cache"))
    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "torch_hub"))
    yield tmp_path
    torch.hub.set_dir(before)


def resnet18_state(seed: int) -> dict[str, torch.Tensor]:
    import timm

    torch.manual_seed(seed)
    return timm.create_model("resnet18", pretrained=False).state_dict()  # with its classifier, as published files are


def backbone_equals(encoder: ImageEncoder, sd: dict[str, torch.Tensor]) -> bool:
    own = encoder.backbone.state_dict()
    return all(torch.equal(own[k], sd[k]) for k in own if k in sd and not k.endswith("num_batches_tracked"))


def test_missing_weights_offline_fail_fast_naming_the_model_and_the_ways_forward(offline):
    t0 = time.monotonic()
    with pytest.raises(PretrainedWeightsUnavailable) as e:
        ImageEncoder(EncoderConfig(image_backbone="resnet18", pretrained=True))
    assert time.monotonic() - t0 < 10
    text = str(e.value)
    assert "'resnet18'" in text and "timm/resnet18.a1_in1k" in text and str(offline / "hf_cache") in text
    assert "--model.encoder.weights PATH" in text and "--model.encoder.pretrained false" in text
    # through the CLI, with the paper's config: a few lines, not a traceback
    with pytest.raises(SystemExit) as e:
        cli_main(["fit", "--config", str(REPO / "conf" / "act.yaml"), "--trainer.max_epochs", "1"])
    message = str(e.value.code)
    assert message.startswith("error: python -m mtil fit: image backbone 'resnet18': pretrained weights") \
        and len(message.splitlines()) <= 4, message


def test_a_local_weights_file_or_hub_cache_folder_is_loaded_and_checked(offline):
    from safetensors.torch import save_file

    sd = resnet18_state(1)
    path = offline / "resnet18.pth"
    torch.save(sd, path)
    enc = ImageEncoder(EncoderConfig(image_backbone="resnet18", weights=str(path)))
    assert backbone_equals(enc, sd) and enc.cfg.resolved_norm == "frozen_bn"
    # a folder in the Hugging Face hub-cache layout (as copied from a machine that downloaded it)
    snap = offline / "copied" / "models--timm--resnet18.a1_in1k" / "snapshots" / "abc123"
    snap.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in resnet18_state(2).items()}, str(snap / "model.safetensors"))
    enc = ImageEncoder(EncoderConfig(image_backbone="resnet18", weights=str(offline / "copied")))
    assert backbone_equals(enc, resnet18_state(2)) and not backbone_equals(enc, sd)
    # pretrained: true finds a copy in timm's own cache without the network
    cache = Path(offline / "hf_cache") / "models--timm--resnet18.a1_in1k"
    (cache / "snapshots" / "def456").mkdir(parents=True)
    (cache / "refs").mkdir()
    (cache / "refs" / "main").write_text("def456")
    save_file({k: v.contiguous() for k, v in resnet18_state(3).items()}, str(cache / "snapshots" / "def456" / "model.safetensors"))
    enc = ImageEncoder(EncoderConfig(image_backbone="resnet18", pretrained=True))
    assert backbone_equals(enc, resnet18_state(3))


def test_weights_that_do_not_fit_are_refused_naming_the_tensors(offline):
    sd = resnet18_state(1)
    sd["conv1.weight"] = torch.zeros(64, 3, 5, 5)
    del sd["layer4.1.bn2.bias"]
    sd["head.extra"] = torch.zeros(3)
    path = offline / "wrong.pth"
    torch.save(sd, path)
    with pytest.raises(ValueError) as e:
        ImageEncoder(EncoderConfig(image_backbone="resnet18", weights=str(path)))
    text = str(e.value)
    assert str(path) in text and "conv1.weight: file (64, 3, 5, 5) vs model (64, 3, 7, 7)" in text
    assert "1 missing (layer4.1.bn2.bias)" in text and "1 unexpected (head.extra)" in text
    # a file that would run code on load is refused as well
    torch.save({"x": torch.zeros(1), "f": time.monotonic}, offline / "code.pth")
    with pytest.raises(ValueError, match="weights-only"):
        ImageEncoder(EncoderConfig(image_backbone="resnet18", weights=str(offline / "code.pth")))


def test_a_trained_checkpoint_rebuilds_without_its_weights_file_or_network(offline):
    cfg = EncoderConfig(image_backbone="resnet18", weights=str(offline / "gone.pth"), pretrained=True)
    with pytest.raises(FileNotFoundError, match="gone.pth"):
        ImageEncoder(cfg)
    with skip_pretrained():  # what evaluate and load_policy use: the checkpoint's state dict holds the weights
        enc = ImageEncoder(cfg)
    assert enc.cfg.resolved_norm == "frozen_bn"
