"""Synthetic LiDAR world (placeholder docstring, expanded below)."""

from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset, generate_sequence

__all__ = ["SynthConfig", "generate_dataset", "generate_sequence"]
