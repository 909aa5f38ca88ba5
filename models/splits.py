"""The labeled split ``D^l`` / ``D^u``: first X% of every sequence (paper protocol) or an
explicit frame list, with a loud warning for classes the labeled set never shows (they can
never be pseudo-labeled)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from models.class_balance import label_counts
from models.classmap import ClassMap
from models.dataset import FrameRef
from models.errors import DataError, LayoutError
from models.formats.semantickitti import read_label
from models.sequence import Sequence


class AbsentClassWarning(UserWarning):
    """A class of the class map has no point in the labeled set."""


@dataclass(frozen=True)
class Split:
    """``labeled`` (``D^l``) and ``unlabeled`` (``D^u``) frame references, plus the names of
    evaluated classes absent from ``D^l``."""

    labeled: list[FrameRef]
    unlabeled: list[FrameRef]
    absent_classes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, object]:
        """Plain-JSON form stored in checkpoints (sequence -> frame indices)."""

        def by_seq(refs: list[FrameRef]) -> dict[str, list[int]]:
            out: dict[str, list[int]] = {}
            for r in refs:
                out.setdefault(str(r.sequence), []).append(r.index)
            return out

        return {
            "labeled": by_seq(self.labeled),
            "unlabeled": by_seq(self.unlabeled),
            "absent_classes": list(self.absent_classes),
        }


def labeled_count(n_frames: int, fraction: float) -> int:
    """Frames labeled in a sequence of ``n_frames`` at ``fraction`` (ceil, at least 1)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"labeled fraction must be in (0, 1], got {fraction}")
    return min(n_frames, max(1, math.ceil(fraction * n_frames - 1e-9)))


def parse_frame_list(spec: str) -> dict[str, list[int]]:
    """``"00:0-9,20;01:3"`` -> ``{"00": [0..9, 20], "01": [3]}`` (sequence name: ranges)."""
    out: dict[str, list[int]] = {}
    for part in filter(None, (p.strip() for p in spec.replace(" ", ";").split(";"))):
        name, sep, ranges = part.partition(":")
        if not sep or not name:
            raise ValueError(f"frame list entry {part!r}: expected SEQ:I,J-K")
        frames = out.setdefault(name, [])
        for item in filter(None, ranges.split(",")):
            lo, dash, hi = item.partition("-")
            try:
                a, b = int(lo), int(hi) if dash else int(lo)
            except ValueError:
                raise ValueError(f"frame list entry {part!r}: {item!r} is not I or I-J") from None
            if a < 0 or b < a:
                raise ValueError(f"frame list entry {part!r}: bad range {item!r}")
            frames.extend(range(a, b + 1))
    return {k: sorted(set(v)) for k, v in out.items()}


def make_split(
    sequences: list[Sequence],
    fraction: float | None = 0.2,
    frames: Mapping[str, list[int]] | None = None,
    classmap: ClassMap | None = None,
) -> Split:
    """Split every sequence into labeled / unlabeled frames.

    ``fraction``: the first ``ceil(fraction * F)`` frames of each sequence are labeled;
    ``frames``: explicit labeled frame indices per sequence name (overrides ``fraction``).
    Every labeled frame must have a label file (else :class:`DataError` naming it). With a
    ``classmap``, classes absent from the labeled set are listed and an
    :class:`AbsentClassWarning` is issued.
    """
    if frames is not None:
        names = {s.name for s in sequences}
        unknown = sorted(set(frames) - names)
        if unknown:
            raise LayoutError(unknown[0], f"not one of the sequences {sorted(names)}")
    labeled: list[FrameRef] = []
    unlabeled: list[FrameRef] = []
    for seq in sequences:
        if frames is not None:
            chosen = set(frames.get(seq.name, []))
            bad = sorted(i for i in chosen if i >= len(seq))
            if bad:
                raise DataError(seq.root, f"labeled frame {bad[0]} outside 0..{len(seq) - 1}")
        else:
            chosen = set(range(labeled_count(len(seq), fraction if fraction is not None else 0.2)))
        for i in range(len(seq)):
            if i in chosen:
                if not seq.has_labels(i):
                    raise DataError(
                        seq.label_path(i), "frame is in the labeled set but has no label file"
                    )
                labeled.append(FrameRef(seq.root, i))
            else:
                unlabeled.append(FrameRef(seq.root, i))
    absent = absent_classes(labeled, classmap) if classmap is not None else []
    if absent:
        warnings.warn(
            AbsentClassWarning(
                f"classes absent from the labeled set (they can never be pseudo-labeled): "
                f"{', '.join(absent)}"
            ),
            stacklevel=2,
        )
    return Split(labeled, unlabeled, absent)


def class_counts(refs: list[FrameRef], classmap: ClassMap) -> np.ndarray:
    """(K,) int64 number of points per training id over the label files of ``refs``."""
    labels = (classmap.to_train(read_label(r.label_path()), r.label_path()) for r in refs)
    return label_counts(labels, classmap.num_classes)


def absent_classes(refs: list[FrameRef], classmap: ClassMap) -> list[str]:
    """Names of evaluated classes with no labeled point in ``refs``."""
    counts = class_counts(refs, classmap)
    names = classmap.class_names
    return [names[k] for k in classmap.evaluated_ids if counts[k] == 0]
