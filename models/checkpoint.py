"""Checkpoints: weights + full network/training config + class map (YAML text) + metrics +
data split + optimizer state and epoch (resumable). Written atomically with ``torch.save``
and read back with ``weights_only=True`` (no pickled code is ever executed)."""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from models.atomic import atomic_write_bytes
from models.classmap import ClassMap
from models.errors import DataError
from models.networks.config import NetworkConfig, saved_network_doc

FORMAT = "concord-checkpoint/1"


@dataclass
class Checkpoint:
    """A trained (or partially trained) network.

    ``state_dict``: weights; ``train_config``: the training config as JSON-able dict;
    ``metrics``: e.g. ``{"loss": [...], "val_miou": 0.61}``; ``split``: labeled/unlabeled
    frames used; ``epoch``: epochs completed; ``optimizer``/``scheduler``: state for resuming.
    """

    network: NetworkConfig
    classmap_yaml: str
    state_dict: dict[str, torch.Tensor]
    train_config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    split: dict[str, Any] = field(default_factory=dict)
    epoch: int = 0
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] | None = None

    def classmap(self) -> ClassMap:
        """The class map the network was trained with."""
        return ClassMap.from_yaml_text(self.classmap_yaml, name="checkpoint", path="<checkpoint>")

    def to_bytes(self) -> bytes:
        doc = {
            "format": FORMAT,
            "network": self.network.model_dump_json(),
            "classmap_yaml": self.classmap_yaml,
            "state_dict": self.state_dict,
            "train_config": json.dumps(self.train_config),
            "metrics": json.dumps(self.metrics),
            "split": json.dumps(self.split),
            "epoch": self.epoch,
            "optimizer": self.optimizer,
            "scheduler": json.dumps(self.scheduler),
        }
        buf = io.BytesIO()
        torch.save(doc, buf)
        return buf.getvalue()


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> str:
    """Write ``ckpt`` atomically to ``path``; returns its SHA-256 hex digest."""
    data = ckpt.to_bytes()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint; :class:`DataError` naming ``path`` when it is not one."""
    p = Path(path)
    try:
        doc = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise DataError(p, "checkpoint file not found") from None
    except Exception as exc:  # torch raises many types for corrupt files
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise DataError(p, f"not a readable checkpoint: {first}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DataError(p, f"not a {FORMAT} file")
    try:
        train_config = json.loads(doc["train_config"])
        if isinstance(train_config, dict) and isinstance(train_config.get("network"), dict):
            train_config["network"] = saved_network_doc(train_config["network"])
        return Checkpoint(
            network=NetworkConfig.model_validate(saved_network_doc(json.loads(doc["network"]))),
            classmap_yaml=str(doc["classmap_yaml"]),
            state_dict=doc["state_dict"],
            train_config=train_config,
            metrics=json.loads(doc["metrics"]),
            split=json.loads(doc["split"]),
            epoch=int(doc["epoch"]),
            optimizer=doc["optimizer"],
            scheduler=json.loads(doc["scheduler"]),
        )
    except (KeyError, ValueError, TypeError) as exc:
        raise DataError(p, f"checkpoint is missing or has a malformed field: {exc}") from exc


def file_sha256(path: str | Path) -> str:
    """SHA-256 hex digest of a file (model version id in manifests)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
