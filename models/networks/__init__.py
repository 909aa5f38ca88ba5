"""Segmentation networks: one family, built by name from a saved config (see :mod:`.registry`)."""

from models.networks.config import BackboneConfig, EncoderConfig, NetworkConfig
from models.networks.registry import build_network, register_network

__all__ = ["BackboneConfig", "EncoderConfig", "NetworkConfig", "build_network", "register_network"]
