"""The review page's frame payload: every array of one frame in one binary response.

Layout (all little-endian)::

    b"CVF1"                 4 bytes magic
    uint32 header_len       bytes of the JSON header that follows
    header                  UTF-8 JSON, padded with spaces to a multiple of 8 bytes
    arrays                  each at ``header["arrays"][name]["offset"]`` (from the first byte
                            after the header), 8-byte aligned, C order

so the browser wraps each array as a typed array view without copying. Pure NumPy; the
route (``app/routes/viewer.py``) reads the blobs and the database.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
import numpy.typing as npt

MAGIC = b"CVF1"
ALIGN = 8


def _pad(n: int) -> int:
    return (-n) % ALIGN


def pack(header: dict[str, Any], arrays: dict[str, npt.NDArray[Any]]) -> bytes:
    """Serialise ``header`` plus ``arrays`` (name -> C-contiguous array) into one payload.

    ``header["arrays"]`` is filled in: ``{name: {"dtype", "shape", "offset", "bytes"}}``.
    """
    index: dict[str, dict[str, Any]] = {}
    chunks: list[bytes] = []
    offset = 0
    for name, arr in arrays.items():
        a = np.ascontiguousarray(arr)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        raw = a.tobytes()
        index[name] = {
            "dtype": a.dtype.name,
            "shape": list(a.shape),
            "offset": offset,
            "bytes": len(raw),
        }
        chunks += [raw, b"\0" * _pad(len(raw))]
        offset += len(raw) + _pad(len(raw))
    head = json.dumps({**header, "arrays": index}, separators=(",", ":")).encode()
    head += b" " * _pad(len(head))
    return b"".join([MAGIC, struct.pack("<I", len(head)), head, *chunks])


def unpack(payload: bytes) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """Inverse of :func:`pack` (used by tests and the benchmark)."""
    if payload[:4] != MAGIC:
        raise ValueError("not a viewer payload (bad magic)")
    (n,) = struct.unpack("<I", payload[4:8])
    header = json.loads(payload[8 : 8 + n])
    base = 8 + n
    arrays = {
        name: np.frombuffer(
            payload, dtype=np.dtype(spec["dtype"]).newbyteorder("<"),
            count=int(np.prod(spec["shape"])), offset=base + spec["offset"],
        ).reshape(spec["shape"])
        for name, spec in header["arrays"].items()
    }  # fmt: skip
    return header, arrays


def move_into(
    xyz: npt.NDArray[np.float32], pose_from: npt.ArrayLike, pose_to: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """Points ``(M, 3)`` of a scan with LiDAR pose ``pose_from`` (4x4, sensor -> world) in
    the sensor frame of ``pose_to``: ``inv(pose_to) @ pose_from @ p``. Float64 transform,
    float32 output; broadcast multiply-adds rather than BLAS (no thread contention)."""
    rel = np.linalg.inv(np.asarray(pose_to, dtype=np.float64)) @ np.asarray(
        pose_from, dtype=np.float64
    )
    rot = rel[:3, :3].astype(np.float32)
    out = xyz[:, 0:1] * rot[:, 0] + xyz[:, 1:2] * rot[:, 1] + xyz[:, 2:3] * rot[:, 2]
    out += rel[:3, 3].astype(np.float32)
    return np.ascontiguousarray(out, dtype=np.float32)


def stride_for(total: int, budget: int) -> int:
    """Keep every ``stride``-th point so that ``total`` points fit in ``budget`` (>= 1)."""
    return max(1, -(-total // max(1, budget)))
