"""Device choice: ``auto`` means CUDA when present, else CPU."""

from __future__ import annotations

import torch


def resolve_device(spec: str = "auto") -> torch.device:
    """``"auto" | "cpu" | "cuda" | "cuda:N"`` -> a torch device (``auto``: cuda if available)."""
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {spec!r} requested but CUDA is not available")
    if spec != "cpu" and not spec.startswith("cuda"):
        raise ValueError(f"device must be auto, cpu or cuda[:N], got {spec!r}")
    return torch.device(spec)
