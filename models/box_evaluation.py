"""Detection AP of box folders: ``PRED/sequences/SS/boxes/NNNNNN.txt`` against the same files
of a dataset (both in the LiDAR-frame format of :mod:`models.formats.boxes`).

Files are paired by name within each sequence; unless ``only_predicted`` every ground-truth
file needs a prediction file (an empty file means "no box predicted"). The metrics are
:func:`models.box_metrics.evaluate_boxes` over all paired frames of all sequences.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from models.box_metrics import CLASSES, evaluate_boxes
from models.errors import LayoutError
from models.formats.boxes import BoxArrays, boxes_to_arrays, read_boxes
from models.metrics import discover_sequences, paired_files

BOXES_DIR = "boxes"


def read_box_pairs(
    data_root: Path, pred_root: Path, seq: str, only_predicted: bool
) -> tuple[list[BoxArrays], list[BoxArrays]]:
    """Ground truth and predictions of one sequence, frame by frame (sorted by name)."""
    pairs = paired_files(
        data_root / "sequences" / seq / BOXES_DIR,
        pred_root / "sequences" / seq / BOXES_DIR,
        "*.txt",
        only_predicted,
        nouns=("box", "ground-truth box"),
    )
    return (
        [boxes_to_arrays(read_boxes(g)) for g, _ in pairs],
        [boxes_to_arrays(read_boxes(p)) for _, p in pairs],
    )


def evaluate_box_folders(
    data_root: Path,
    pred_root: Path,
    sequences: Sequence[str] | None = None,
    only_predicted: bool = False,
    classes: Sequence[str] = CLASSES,
    max_range: float | None = None,
) -> dict[str, Any]:
    """:func:`evaluate_boxes` of the paired files, plus ``sequences``, ``classes`` and
    ``max_range``. ``sequences``: e.g. ``["08"]`` (digits zero-padded to two); ``None`` =
    every sequence of ``pred_root`` with a ``boxes`` folder."""
    data_root, pred_root = Path(data_root), Path(pred_root)
    for root in (data_root, pred_root):
        if not root.is_dir():
            raise LayoutError(root, "folder not found")
    if sequences is None:
        seqs = discover_sequences(pred_root, BOXES_DIR)
        if not seqs:
            raise LayoutError(pred_root / "sequences", "no sequence has a boxes folder")
    else:
        seqs = [f"{int(s):02d}" if s.isdigit() else s for s in sequences]
    gt: list[BoxArrays] = []
    pred: list[BoxArrays] = []
    for seq in seqs:
        g, p = read_box_pairs(data_root, pred_root, seq, only_predicted)
        gt += g
        pred += p
    out = evaluate_boxes(gt, pred, classes, max_range)
    out.update(sequences=seqs, classes=list(classes), max_range=max_range)
    return out
