"""Plain ``nn.Module`` building blocks (no Lightning here)."""

from mtil.nn.backbone import (
    BackboneConfig,
    KVCache,
    LSTMBackbone,
    LSTMState,
    MambaBackbone,
    MambaBackboneState,
    SequenceBackbone,
    TransformerBackbone,
    build_backbone,
)
from mtil.nn.encoders import EncoderConfig, ImageEncoder, ObservationEncoder
from mtil.nn.history import WindowedBackbone, WindowState
from mtil.nn.mamba2 import HAS_MAMBA_SSM, Mamba2, Mamba2State

__all__ = [
    "HAS_MAMBA_SSM", "BackboneConfig", "EncoderConfig", "ImageEncoder", "KVCache", "LSTMBackbone", "LSTMState",
    "Mamba2", "Mamba2State", "MambaBackbone", "MambaBackboneState", "ObservationEncoder", "SequenceBackbone",
    "TransformerBackbone", "WindowState", "WindowedBackbone", "build_backbone",
]
