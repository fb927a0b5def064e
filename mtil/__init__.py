"""MTIL: Mamba Temporal Imitation Learning."""

__version__ = "0.1.0"
