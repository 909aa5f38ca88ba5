"""Single scans as PCD (pypcd4) and PLY (plyfile), the formats annotation tools export.

A scan is ``points: (N, 4) float32`` x, y, z (m), intensity, plus optional ``labels: (N,)
uint32`` raw SemanticKITTI ids (instance in the high 16 bits). Writers emit the fields
``x y z intensity [label]``; readers also accept the field names other tools use for intensity
(``intensity``, ``i``, ``reflectance``, ``remission``, ``scalar_intensity``) and labels
(``label``, ``labels``, ``semantic``, ``class``, ``scalar_label``). A file without an intensity
field reads with intensity 0. Any unreadable or malformed file raises
:class:`UnreadableFileError` naming it.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
from plyfile import PlyData, PlyElement
from pypcd4.pypcd4 import Encoding, PointCloud

from models.atomic import atomic_open
from models.checks import check_label_array
from models.errors import ScanSizeError, UnreadableFileError
from models.formats.semantickitti import read_bin, read_label

F32 = npt.NDArray[np.float32]
U32 = npt.NDArray[np.uint32]
Scan = tuple[F32, U32 | None]

POINT_SUFFIXES = (".bin", ".pcd", ".ply")
_INTENSITY_NAMES = ("intensity", "i", "reflectance", "remission", "scalar_intensity")
_LABEL_NAMES = ("label", "labels", "semantic", "class", "scalar_label")
_PCD_ENCODINGS = {
    "binary": Encoding.BINARY,
    "ascii": Encoding.ASCII,
    "binary_compressed": Encoding.BINARY_COMPRESSED,
}


# ---------------------------------------------------------------------------- shared
def _one_line(exc: BaseException, limit: int = 200) -> str:
    """A library exception as one short line (CLI and HTTP errors are single lines)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _pick(names: tuple[str, ...], wanted: tuple[str, ...]) -> str | None:
    """The first field of ``names`` whose lower-cased name is in ``wanted``."""
    lower = {n.lower(): n for n in names}
    return next((lower[w] for w in wanted if w in lower), None)


def _from_struct(data: npt.NDArray[np.void], path: Path) -> Scan:
    """Structured per-point array -> ``(points (N, 4) float32, labels (N,) uint32 | None)``."""
    names = tuple(data.dtype.names or ())
    xyz = [_pick(names, (c,)) for c in ("x", "y", "z")]
    if any(c is None for c in xyz):
        raise UnreadableFileError(path, f"no x, y, z fields (fields: {', '.join(names) or 'none'})")
    inten = _pick(names, _INTENSITY_NAMES)
    pts = np.zeros((len(data), 4), dtype=np.float32)
    for col, name in enumerate([*xyz, inten]):
        if name is None:
            continue  # no intensity field: documented as 0
        field = np.asarray(data[name])
        if field.ndim != 1:
            raise UnreadableFileError(
                path, f"field {name!r} has {field.shape[1:]} values per point"
            )
        pts[:, col] = field
    lab_name = _pick(names, _LABEL_NAMES)
    if lab_name is None:
        return pts, None
    return pts, _label_field(np.asarray(data[lab_name]), lab_name, path)


def _label_field(raw: npt.NDArray[np.generic], name: str, path: Path) -> U32:
    """A label field of any numeric dtype as uint32; floats must hold whole non-negative ids."""
    if raw.ndim != 1:
        raise UnreadableFileError(
            path, f"label field {name!r} has {raw.shape[1:]} values per point"
        )
    if raw.dtype.kind == "f":
        vals = raw.astype(np.float64)
        ok = np.isfinite(vals) & (vals >= 0) & (vals <= np.iinfo(np.uint32).max)
        if not ok.all() or (vals != np.round(vals)).any():
            raise UnreadableFileError(path, f"label field {name!r} holds non-integer values")
    elif raw.dtype.kind not in "ui":
        raise UnreadableFileError(path, f"label field {name!r} has non-numeric type {raw.dtype}")
    elif raw.dtype.kind == "i" and raw.size and int(raw.min()) < 0:
        raise UnreadableFileError(path, f"label field {name!r} holds negative ids")
    return raw.astype(np.uint32)


def _checked(points: npt.ArrayLike, labels: npt.ArrayLike | None, path: Path) -> Scan:
    """Writer inputs as ``(N, 4) float32`` points and ``(N,) uint32`` labels (NaN allowed)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ScanSizeError(path, f"points must have shape (N, 4) x,y,z,intensity, got {arr.shape}")
    pts = np.ascontiguousarray(arr, dtype=np.float32)
    lab = None if labels is None else check_label_array(labels, len(pts), path)
    return pts, lab


# ---------------------------------------------------------------------------- PCD
def read_pcd(path: str | Path) -> Scan:
    """Read a PCD file (ascii, binary or binary_compressed) -> ``(points, labels | None)``.

    ``points``: (N, 4) float32 x, y, z (m), intensity; ``labels``: (N,) uint32 or ``None``.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            cloud = PointCloud.from_fileobj(fh)
        # ascii files with one point parse to a 0-d record
        data = np.atleast_1d(np.asarray(cloud.pc_data))
        expected = int(cloud.metadata.points)
    except OSError as exc:
        raise UnreadableFileError(p, f"cannot read PCD: {exc.strerror or exc}") from exc
    except Exception as exc:  # pypcd4 raises many types on malformed headers/data
        raise UnreadableFileError(p, f"not a valid PCD file ({_one_line(exc)})") from exc
    if len(data) != expected:  # pypcd4 reads a cut-off payload without complaint
        raise UnreadableFileError(p, f"header declares {expected} points, data holds {len(data)}")
    return _from_struct(data, p)


def write_pcd(
    path: str | Path,
    points: npt.ArrayLike,
    labels: npt.ArrayLike | None = None,
    encoding: Literal["binary", "ascii", "binary_compressed"] = "binary",
) -> None:
    """Write ``(N, 4)`` points (+ ``(N,)`` uint32 ``label`` field) as PCD, atomically."""
    p = Path(path)
    pts, lab = _checked(points, labels, p)
    cols: list[npt.NDArray[np.generic]] = [pts[:, i] for i in range(4)]
    fields = ["x", "y", "z", "intensity"]
    types: list[type[np.generic]] = [np.float32] * 4
    if lab is not None:
        cols.append(lab)
        fields.append("label")
        types.append(np.uint32)
    cloud = PointCloud.from_points(cols, fields, types)
    buf = io.BytesIO()
    if encoding == "ascii":
        # pypcd4 prints floats as %.10f, which loses digits of small values; %.9g is the
        # shortest format that round-trips every float32 exactly.
        buf.write(cloud.metadata.compose_header(data=Encoding.ASCII).encode())
        if len(pts):
            np.savetxt(buf, cloud.pc_data, ["%.9g"] * 4 + ["%u"] * (lab is not None))
    else:
        cloud.save(buf, encoding=_PCD_ENCODINGS[encoding])
    with atomic_open(p) as fh:
        fh.write(buf.getvalue())


# ---------------------------------------------------------------------------- PLY
def read_ply(path: str | Path) -> Scan:
    """Read the ``vertex`` element of a PLY file (ascii or binary) -> ``(points, labels | None)``.

    ``points``: (N, 4) float32 x, y, z (m), intensity; ``labels``: (N,) uint32 or ``None``.
    """
    p = Path(path)
    try:
        ply = PlyData.read(str(p))
        if "vertex" not in ply:
            raise UnreadableFileError(p, "PLY file has no 'vertex' element")
        data = np.asarray(ply["vertex"].data)
    except UnreadableFileError:
        raise
    except OSError as exc:
        raise UnreadableFileError(p, f"cannot read PLY: {exc.strerror or exc}") from exc
    except Exception as exc:  # plyfile raises parse errors, ValueError, struct errors...
        raise UnreadableFileError(p, f"not a valid PLY file ({_one_line(exc)})") from exc
    return _from_struct(data, p)


def write_ply(
    path: str | Path,
    points: npt.ArrayLike,
    labels: npt.ArrayLike | None = None,
    binary: bool = True,
) -> None:
    """Write ``(N, 4)`` points (+ ``(N,)`` uint32 ``label``) as a PLY ``vertex`` element."""
    p = Path(path)
    pts, lab = _checked(points, labels, p)
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    if lab is not None:
        dtype.append(("label", "<u4"))
    rec = np.empty(len(pts), dtype=dtype)
    for i, name in enumerate(("x", "y", "z", "intensity")):
        rec[name] = pts[:, i]
    if lab is not None:
        rec["label"] = lab
    ply = PlyData([PlyElement.describe(rec, "vertex")], text=not binary, byte_order="<")
    with atomic_open(p) as fh:
        ply.write(fh)


# ---------------------------------------------------------------------------- any scan
def sibling_label_path(bin_path: str | Path) -> Path:
    """``velodyne/NNNNNN.bin`` -> ``labels/NNNNNN.label`` beside it, else ``NNNNNN.label``."""
    p = Path(bin_path)
    if p.parent.name == "velodyne":
        return p.parent.parent / "labels" / f"{p.stem}.label"
    return p.with_suffix(".label")


def read_scan(path: str | Path) -> Scan:
    """Read one scan of any supported format (``.bin``, ``.pcd``, ``.ply``).

    For ``.bin`` the labels come from the SemanticKITTI sibling ``.label`` file when it exists.
    Returns ``(points (N, 4) float32, labels (N,) uint32 | None)``.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".pcd":
        return read_pcd(p)
    if suffix == ".ply":
        return read_ply(p)
    if suffix == ".bin":
        pts = read_bin(p)
        lab_path = sibling_label_path(p)
        return pts, (read_label(lab_path) if lab_path.is_file() else None)
    raise UnreadableFileError(
        p, f"unknown scan format {suffix!r}; expected one of {POINT_SUFFIXES}"
    )
