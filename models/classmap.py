"""SemanticKITTI-style class maps: raw label ids <-> training ids.

A class map is the dataset YAML (``labels``, ``learning_map``, ``learning_map_inv``,
``learning_ignore``, optional ``color_map``). Training id 0 is the ignore class.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from models.errors import DataError, UnknownLabelError

BUILTIN_MAPS = ("semantic-kitti", "semantic-kitti-all")
IGNORE_ID = 0
_REQUIRED_KEYS = ("labels", "learning_map", "learning_map_inv")
# libyaml's safe loader when present: ~10x faster than the pure-Python one, same semantics.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


@dataclass(frozen=True)
class ClassMap:
    """A loaded class map.

    ``labels``: raw id -> name; ``learning_map``: raw id -> training id;
    ``learning_map_inv``: training id -> raw id; ``ignore``: training ids excluded from
    loss and metrics (always contains 0).
    """

    name: str
    labels: dict[int, str]
    learning_map: dict[int, int]
    learning_map_inv: dict[int, int]
    ignore: frozenset[int]
    color_map: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    # ------------------------------------------------------------------ loading
    @classmethod
    def builtin(cls, name: str = "semantic-kitti") -> ClassMap:
        """Load a shipped map: ``semantic-kitti`` (20 classes) or ``semantic-kitti-all`` (26)."""
        if name not in BUILTIN_MAPS:
            raise ValueError(f"unknown built-in class map {name!r}; choose from {BUILTIN_MAPS}")
        text = resources.files("models.package_data").joinpath(f"{name}.yaml").read_text("utf-8")
        return cls.from_yaml_text(text, name=name, path=f"<builtin {name}>")

    @classmethod
    def load(cls, path: str | Path) -> ClassMap:
        """Load a user's YAML file with the SemanticKITTI keys."""
        p = Path(path)
        try:
            text = p.read_text("utf-8")
        except OSError as exc:
            raise DataError(p, f"cannot read class map: {exc.strerror}") from exc
        return cls.from_yaml_text(text, name=p.stem, path=str(p))

    @classmethod
    def resolve(cls, spec: str | Path | None) -> ClassMap:
        """A built-in name, a YAML path, or ``None`` for the default ``semantic-kitti``."""
        if spec is None:
            return cls.builtin()
        if str(spec) in BUILTIN_MAPS:
            return cls.builtin(str(spec))
        return cls.load(spec)

    @classmethod
    def from_yaml_text(cls, text: str, name: str = "custom", path: str = "<yaml>") -> ClassMap:
        """Parse YAML text; raises :class:`DataError` naming ``path`` on any problem."""
        try:
            doc = yaml.load(text, Loader=_YAML_LOADER)
        except yaml.YAMLError as exc:
            raise DataError(path, f"not valid YAML: {exc}") from exc
        if not isinstance(doc, dict):
            raise DataError(path, "class map must be a YAML mapping")
        missing = [k for k in _REQUIRED_KEYS if k not in doc]
        if missing:
            raise DataError(path, f"class map lacks required keys: {', '.join(missing)}")
        try:
            labels = {int(k): str(v) for k, v in doc["labels"].items()}
            lmap = {int(k): int(v) for k, v in doc["learning_map"].items()}
            linv = {int(k): int(v) for k, v in doc["learning_map_inv"].items()}
            ign = {int(k) for k, v in (doc.get("learning_ignore") or {}).items() if v}
            colors = {
                int(k): (int(v[0]), int(v[1]), int(v[2]))
                for k, v in (doc.get("color_map") or {}).items()
            }
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            raise DataError(path, f"class map has a malformed entry: {exc}") from exc
        if any(k < 0 or k > 0xFFFF for k in lmap):
            raise DataError(path, "raw label ids must fit in 16 bits")
        train_ids = set(linv)
        if set(range(len(train_ids))) != train_ids:
            raise DataError(path, "learning_map_inv keys must be 0..K-1")
        bad = sorted({v for v in lmap.values() if v not in train_ids})
        if bad:
            raise DataError(path, f"learning_map targets {bad} missing from learning_map_inv")
        return cls(
            name=name,
            labels=labels,
            learning_map=lmap,
            learning_map_inv=linv,
            ignore=frozenset(ign | {IGNORE_ID}),
            color_map=colors,
            source=doc,
        )

    def to_yaml(self) -> str:
        """Serialise to the SemanticKITTI YAML layout (round-trips through ``from_yaml_text``)."""
        doc = {
            "labels": dict(self.labels),
            "color_map": {k: list(v) for k, v in self.color_map.items()},
            "learning_map": dict(self.learning_map),
            "learning_map_inv": dict(self.learning_map_inv),
            "learning_ignore": {k: k in self.ignore for k in self.learning_map_inv},
        }
        return yaml.safe_dump(doc, sort_keys=False)

    # ------------------------------------------------------------------ queries
    @property
    def num_classes(self) -> int:
        """K: number of training ids including the ignore id 0."""
        return len(self.learning_map_inv)

    @property
    def class_names(self) -> list[str]:
        """Name of every training id 0..K-1 (id 0 is the ignore class)."""
        return [
            self.labels.get(self.learning_map_inv[i], f"class-{i}") for i in range(self.num_classes)
        ]

    @property
    def evaluated_ids(self) -> list[int]:
        """Training ids that count in mIoU (all but the ignored ones)."""
        return [i for i in range(self.num_classes) if i not in self.ignore]

    def _lut(self) -> npt.NDArray[np.int64]:
        """(65536,) int64: raw semantic id -> training id, -1 for ids the map lacks."""
        cached: npt.NDArray[np.int64] | None = self.__dict__.get("_lut_cache")
        if cached is None:
            cached = np.full(0x10000, -1, dtype=np.int64)
            n = len(self.learning_map)
            raw = np.fromiter(self.learning_map.keys(), dtype=np.int64, count=n)
            cached[raw] = np.fromiter(self.learning_map.values(), dtype=np.int64, count=n)
            # Frozen dataclass: cache via __dict__ (the map never changes after loading).
            self.__dict__["_lut_cache"] = cached
        return cached

    def known_mask(self) -> npt.NDArray[np.bool_]:
        """(65536,) bool: True for raw semantic ids present in ``learning_map``."""
        return np.asarray(self._lut() >= 0)

    def name_of(self, raw_id: int) -> str:
        """Name of raw semantic id ``raw_id`` (low 16 bits), or ``unknown-<id>``."""
        sem = int(raw_id) & 0xFFFF
        return self.labels.get(sem, f"unknown-{sem}")

    def to_train(
        self, raw: npt.NDArray[np.uint32], path: str | Path = "<labels>"
    ) -> npt.NDArray[np.int64]:
        """Raw uint32 labels (semantic id in the low 16 bits) -> training ids, shape kept.

        Raises :class:`UnknownLabelError` naming ``path`` when an id is not in the map.
        """
        sem = np.asarray(raw, dtype=np.uint32) & np.uint32(0xFFFF)
        out: npt.NDArray[np.int64] = self._lut()[sem]
        if (out < 0).any():
            unknown = np.unique(sem[out < 0])[:10].tolist()
            raise UnknownLabelError(path, f"label ids {unknown} are not in class map {self.name!r}")
        return out

    def unknown_ids(self, raw: npt.NDArray[np.uint32]) -> list[int]:
        """Semantic ids present in ``raw`` that the map does not know."""
        sem = np.unique(np.asarray(raw, dtype=np.uint32) & np.uint32(0xFFFF))
        return [int(s) for s in sem if int(s) not in self.learning_map]

    def to_raw(self, train: npt.NDArray[np.integer[Any]]) -> npt.NDArray[np.uint32]:
        """Training ids -> raw uint32 ids via ``learning_map_inv`` (instance bits zero)."""
        lut = np.array([self.learning_map_inv[i] for i in range(self.num_classes)], dtype=np.uint32)
        return lut[np.asarray(train, dtype=np.int64)]
