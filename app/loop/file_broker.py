"""The embedded broker: kombu's filesystem transport, with whole-file messages.

kombu's filesystem channel creates a message file under its final ``*.msg`` name and only
then writes the bytes, while a consumer moves and reads any ``*.msg`` file without a lock.
A consumer can therefore take a message before it is written and fail on an empty payload
(a worker died of ``JSONDecodeError`` on a beat tick this way). Here a producer writes
under a name no consumer matches and renames the file into place, and a consumer claims a
message by renaming it into the processed folder. Both renames stay within one filesystem,
so they are atomic: a consumer sees a whole message or none, and exactly one consumer wins
each message.

The exchange tables (which queue is bound to which exchange, read on every publish) get the
same treatment. kombu creates a table file by opening it for writing, which truncates it
before the lock is taken: two processes that bind their queues at once on a fresh broker
folder (``concord up`` starting its workers) can lose one binding, and a publisher can read
an empty table. Here every change to a table is a read-modify-write under an exclusive lock
on a sidecar ``.lock`` file, and the new table replaces the old one by a rename, so a
reader sees a whole table and no change is lost. Selected by
:func:`app.loop.enqueue.broker_transport`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from queue import Empty
from time import monotonic
from typing import Any

from kombu.exceptions import ChannelError
from kombu.transport import filesystem, virtual
from kombu.utils.json import dumps, loads

from models.atomic import atomic_write_bytes

# A message is written as "<name>.part" with a leading dot: kombu's consumers match
# "<anything>.<queue>.msg" after the first dot, which such a name never gives.
PARTIAL_PREFIX, PARTIAL_SUFFIX = ".", ".part"

Binding = filesystem.exchange_queue_t  # (routing_key, pattern, queue)
log = logging.getLogger(__name__)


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

    def _queue_bind(self, exchange: str, routing_key: str, pattern: str, queue: str) -> None:
        """Add ``queue``'s binding to ``exchange``'s table (first, as kombu does)."""
        new = Binding(routing_key or "", pattern or "", queue or "")
        self._update_table(exchange, lambda table: table if new in table else [new, *table])

    def _delete(
        self, queue: str, exchange: str, routing_key: str, pattern: str, *args: Any, **kwargs: Any
    ) -> None:
        """Delete ``queue`` and remove its binding from ``exchange``'s table."""
        # the virtual channel's delete (the queue's messages), not kombu's filesystem one,
        # whose table rewrite this replaces
        virtual.Channel._delete(self, queue, exchange, routing_key, pattern, *args, **kwargs)
        old = Binding(routing_key or "", pattern or "", queue or "")
        self._update_table(exchange, lambda table: [b for b in table if b != old])

    def _update_table(
        self, exchange: str, change: Callable[[list[Binding]], list[Binding]]
    ) -> None:
        """Replace ``exchange``'s table with ``change(table)``, one writer at a time."""
        file = self._exchange_file(exchange)  # validates the name
        try:
            self.control_folder.mkdir(parents=True, exist_ok=True)
            with open(file.with_name(file.name + ".lock"), "ab") as guard:
                filesystem.lock(guard, filesystem.LOCK_EX)  # released when closed
                try:
                    raw = file.read_bytes()
                except FileNotFoundError:
                    raw = b""
                table = _parse_table(raw, exchange)
                new = change(table or [])
                if new == table:  # never for a missing or cut table (None)
                    return
                atomic_write_bytes(file, dumps(new).encode())
        except OSError as exc:
            raise ChannelError(f"Cannot update the bindings of exchange {exchange!r}") from exc


def _parse_table(raw: bytes, exchange: str) -> list[Binding] | None:
    """The bindings in a table file's bytes; None for a missing, empty or unreadable table.
    An empty or unreadable one is a table kombu's own writer left cut (a broker folder from
    before this transport): it is started afresh, and every process binds its queues again
    when it connects."""
    if not raw.strip():
        return None
    try:
        return [Binding(*b) for b in loads(raw)]
    except (ValueError, TypeError):
        log.warning("the bindings of exchange %r were unreadable; starting them afresh", exchange)
        return None


class Transport(filesystem.Transport):
    """kombu's filesystem transport over :class:`Channel`."""

    Channel = Channel
