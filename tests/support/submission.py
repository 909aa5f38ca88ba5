"""The checks of the official SemanticKITTI ``validate_submission.py`` on a predictions zip:
explicit ``sequences/``, ``sequences/SS/`` and ``sequences/SS/predictions/`` directory
entries, and for every scan of every sequence a ``.label`` of one uint32 per point."""

from __future__ import annotations

import zipfile
from pathlib import Path


def check_submission(zf: zipfile.ZipFile, data_root: Path, sequences: list[str]) -> None:
    """Raise ``AssertionError`` naming the first missing entry or wrong-sized label."""
    names = set(zf.namelist())
    assert "sequences/" in names, "no sequences/ directory entry"
    for seq in sequences:
        for d in (f"sequences/{seq}/", f"sequences/{seq}/predictions/"):
            assert d in names, f"missing directory entry {d}"
        for scan in sorted((data_root / seq / "velodyne").glob("*.bin")):
            member = f"sequences/{seq}/predictions/{scan.stem}.label"
            assert member in names, f"missing {member}"
            points = scan.stat().st_size // 16
            size = zf.getinfo(member).file_size
            assert size == 4 * points, f"{member}: {size} bytes for {points} points"
