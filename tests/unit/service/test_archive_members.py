"""The upload's raw tar header walk counts what ``tarfile`` reads, in every tar format, and
member names are shown printable and short."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import pytest

from app.problems import Problem, printable
from app.upload import count_tar_members, sniff


def _tar(path: Path, names: list[str], mode: str = "w", **kw: object) -> Path:
    with tarfile.open(path, mode, **kw) as tf:  # type: ignore[call-overload]
        for i, name in enumerate(names):
            info = tarfile.TarInfo(name)
            if name.endswith("/"):
                info.type = tarfile.DIRTYPE
                tf.addfile(info)
            else:
                data = bytes(i * 700)  # data spanning blocks, skipped by the walk
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
    return path


NAMES = ["00/", "00/velodyne/", "00/velodyne/000000.bin", "00/poses.txt"]
NAMES += ["00/" + "long-name-" * 20 + f"{i}.bin" for i in range(3)]  # need pax/GNU headers
NAMES += ["00/\u00e9t\u00e9/caf\u00e9.txt"]


@pytest.mark.parametrize(
    ("mode", "fmt"),
    [
        ("w", tarfile.PAX_FORMAT),
        ("w", tarfile.GNU_FORMAT),
        ("w:gz", tarfile.PAX_FORMAT),
        ("w:gz", tarfile.GNU_FORMAT),
    ],
)
def test_the_walk_counts_what_tarfile_reads(tmp_path: Path, mode: str, fmt: int) -> None:
    path = _tar(tmp_path / "a.tar", NAMES, mode, format=fmt)
    with tarfile.open(path) as tf:
        assert len(tf.getmembers()) == len(NAMES)
    assert count_tar_members(path, 1000) == len(NAMES)
    with pytest.raises(Problem) as exc:
        count_tar_members(path, len(NAMES) - 1)
    assert exc.value.status == 413


def test_ustar_v7_and_empty_tars(tmp_path: Path) -> None:
    ustar = _tar(tmp_path / "u.tar", NAMES[:4], format=tarfile.USTAR_FORMAT)
    assert count_tar_members(ustar, 10) == 4 and sniff(ustar) == "tar"
    body = bytearray(ustar.read_bytes())
    body[257:500] = bytes(243)  # the first header as v7 writes it: no magic
    body[148:156] = b" " * 8
    body[148:156] = b"%06o\0 " % sum(body[:512])
    v7 = tmp_path / "v7.tar"
    v7.write_bytes(bytes(body))
    assert sniff(v7) == "tar" and count_tar_members(v7, 10) == 4
    empty = _tar(tmp_path / "e.tar", [])
    assert sniff(empty) == "tar" and count_tar_members(empty, 10) == 0
    text = tmp_path / "t.txt"
    text.write_bytes(b"not an archive at all " * 40)
    assert sniff(text) is None


def test_printable_names() -> None:
    assert printable("velodyne/\udcff00000.bin") == "velodyne/\\xff00000.bin"
    assert printable("a\nb\u202ec") == "a\\x0ab\\u202ec"
    assert printable("caf\u00e9") == "caf\u00e9"
    long = "d/" * 500 + "end.bin"
    shown = printable(long)
    assert len(shown) <= 160 and shown.startswith("d/d/") and shown.endswith("end.bin")
    assert "..." in shown
