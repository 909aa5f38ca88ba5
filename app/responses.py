"""Download responses: blobs streamed with their length, ETag and a safe file name."""

from __future__ import annotations

import re

from fastapi.responses import StreamingResponse

from app.problems import not_found
from app.storage import BlobStore

OCTET = "application/octet-stream"
NPY = "application/x-npy"
ZIP = "application/zip"


def attachment(filename: str) -> str:
    """A ``Content-Disposition`` value; names from archives are reduced to safe characters."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", filename)[:200] or "download"
    return f'attachment; filename="{safe}"'


def blob_response(
    store: BlobStore, blob_id: str | None, filename: str, media_type: str = OCTET
) -> StreamingResponse:
    """Stream a blob as a download named ``filename`` (blob ids are content hashes, so the
    ETag is the id); 404 naming the file when there is no blob."""
    if blob_id is None:
        raise not_found("file", filename)
    return StreamingResponse(
        store.iter_chunks(blob_id),
        media_type=media_type,
        headers={
            "Content-Disposition": attachment(filename),
            "Content-Length": str(store.size(blob_id)),
            "ETag": f'"{blob_id}"',
        },
    )
