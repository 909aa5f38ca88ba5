"""What the engine commands of both tasks share: the run folder's files, the training
progress bar and the ``--epochs`` rule (``app.cli.engine`` and ``app.cli.detection`` both
import this module, so neither imports the other's internals)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from models.sequence import Sequence
    from models.training import TrainConfig

RUN_FILE = "run.json"
STUDENT_FILE = "student.pt"


def explicit_epochs(cfg: TrainConfig, epochs: int | None) -> TrainConfig:
    """``--epochs`` wins over a step budget of the config file (``steps:``)."""
    return cfg if epochs is None else cfg.model_copy(update={"steps": None})


class ProgressBar:
    """tqdm bar fed by the training progress callback."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar: Any = None

    def __call__(self, epoch: int, step: int, total: int, loss: float) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, desc=self.desc, unit="step", leave=True)
            self.bar.update(step - 1)
        self.bar.update(1)
        self.bar.set_postfix(epoch=epoch + 1, loss=f"{loss:.3f}")
        if step >= total:
            self.bar.close()


def load_run(run_dir: Path) -> dict[str, Any]:
    """``RUN/run.json`` of ``train-teachers``; ValueError naming the file when unusable."""
    p = run_dir / RUN_FILE
    try:
        run: dict[str, Any] = json.loads(p.read_text("utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: not a teacher run folder (no {RUN_FILE})") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: unreadable run file: {exc}") from exc
    if not run.get("teachers"):
        raise ValueError(f"{p}: lists no teachers")
    return run


def labeled_by_name(split: dict[str, Any]) -> dict[str, set[int]]:
    """The labeled frame indices of a saved split, by sequence folder name."""
    return {Path(k).name: set(v) for k, v in (split.get("labeled") or {}).items()}


def student_frames(data: Path, manifest: dict[str, Any]) -> Iterator[tuple[Sequence, int, bool]]:
    """``(sequence, index, pseudo)`` for every frame of ``data`` a student trains on, in
    folder order: the labeled frames the pseudo-label ``manifest`` records (``pseudo``
    False) and the frames it pseudo-labeled (True)."""
    from models.sequence import find_sequences

    labeled = labeled_by_name({"labeled": manifest.get("labeled", {})})
    pseudo = {k: set(v) for k, v in manifest.get("frames", {}).items()}
    for seq in find_sequences(data):
        for i in range(len(seq)):
            if i in labeled.get(seq.name, set()):
                yield seq, i, False
            elif i in pseudo.get(seq.name, set()):
                yield seq, i, True
