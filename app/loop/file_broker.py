"""The embedded broker: kombu's filesystem transport, with whole-file messages.

kombu's filesystem channel creates a message file under its final ``*.msg`` name and only
then writes the bytes, while a consumer moves and reads any ``*.msg`` file without a lock.
A consumer can therefore take a message before it is written and fail on an empty payload
(a worker died of ``JSONDecodeError`` on a beat tick this way). Here a producer writes
under a name no consumer matches and renames the file into place, and a consumer claims a
message by renaming it into the processed folder. Both renames stay within one filesystem,
so they are atomic: a consumer sees a whole message or none, and exactly one consumer wins
each message. Selected by :func:`app.loop.enqueue.broker_transport`.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from queue import Empty
from time import monotonic
from typing import Any

from kombu.exceptions import ChannelError
from kombu.transport import filesystem
from kombu.utils.json import dumps, loads

# A message is written as "<name>.part" with a leading dot: kombu's consumers match
# "<anything>.<queue>.msg" after the first dot, which such a name never gives.
PARTIAL_PREFIX, PARTIAL_SUFFIX = ".", ".part"


class Channel(filesystem.Channel):
    """Filesystem channel whose messages appear whole and are taken by one consumer."""

    # kombu's filesystem channel's signature, which differs from its abstract base's
    def _put(self, queue: str, payload: Any, **kwargs: Any) -> None:  # type: ignore[override]
        """Write ``payload`` under a partial name, then rename it into ``queue``."""
        name = f"{round(monotonic() * 1000)}_{uuid.uuid4()}.{queue}.msg"
        final = os.path.join(self.data_folder_out, name)
        partial = os.path.join(self.data_folder_out, PARTIAL_PREFIX + name + PARTIAL_SUFFIX)
        try:
            with open(partial, "wb") as f:
                f.write(dumps(payload).encode())
            os.replace(partial, final)
        except OSError as exc:
            with contextlib.suppress(FileNotFoundError):
                os.remove(partial)
            raise ChannelError(f"Cannot add a message to queue {queue!r}") from exc

    def _get(self, queue: str, timeout: float | None = None) -> Any:
        """The oldest message of ``queue``, claimed by renaming it out of the data folder."""
        wanted = f"{queue}.msg"
        claimed_dir = Path(self.processed_folder)
        # so that a FileNotFoundError of the rename below means "taken", never "no folder"
        claimed_dir.mkdir(parents=True, exist_ok=True)
        for name in sorted(os.listdir(self.data_folder_in)):
            if name.partition(".")[2] != wanted:
                continue
            claimed = claimed_dir / name
            try:
                os.rename(os.path.join(self.data_folder_in, name), claimed)
            except FileNotFoundError:  # another consumer took it first
                continue
            try:
                payload = claimed.read_bytes()
                if not self.store_processed:
                    claimed.unlink()
            except OSError as exc:
                raise ChannelError(f"Cannot read a message of queue {queue!r}") from exc
            return loads(payload)
        raise Empty()


class Transport(filesystem.Transport):
    """kombu's filesystem transport over :class:`Channel`."""

    Channel = Channel
