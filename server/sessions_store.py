"""A small cache of open SessionReaders for the REST API (opening one CRC-checks the whole session).

A reader is leased for the length of one request (`with readers.use(path) as r:`): one evicted or forgotten
while another request still reads it is closed when that lease ends, never under the read (its file
descriptors could otherwise be closed, and their numbers reused by another file, mid-request).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from drivelab.core.recording import SessionReader


@dataclass
class _Entry:
    reader: SessionReader
    users: int = 0
    dropped: bool = False  # out of the cache: close once no request uses it


class SessionReaders:
    """Up to `size` open readers, least recently used closed first; refreshed on every use."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._readers: OrderedDict[str, _Entry] = OrderedDict()
        self._lock = threading.Lock()

    @contextmanager
    def use(self, path: str | Path) -> Iterator[SessionReader]:
        """An open reader of the session at path, up to date with every frame synced so far."""
        key = str(path)
        with self._lock:
            entry = self._readers.pop(key, None)
            if entry is None:
                entry = _Entry(SessionReader(path))
            else:
                try:
                    entry.reader.refresh()
                except BaseException:
                    self._drop(entry)  # out of the cache already: do not leak its files
                    raise
            entry.users += 1
            self._readers[key] = entry
            while len(self._readers) > self.size:
                self._drop(self._readers.popitem(last=False)[1])
        try:
            yield entry.reader
        finally:
            with self._lock:
                entry.users -= 1
                if entry.dropped and entry.users == 0:
                    entry.reader.close()

    def _drop(self, entry: _Entry) -> None:
        """Close entry's reader now, or when its last lease ends (caller holds the lock)."""
        entry.dropped = True
        if entry.users == 0:
            entry.reader.close()

    def forget(self, path: str | Path) -> None:
        """Close the reader of path (before the folder moves)."""
        with self._lock:
            entry = self._readers.pop(str(path), None)
            if entry is not None:
                self._drop(entry)

    def close(self) -> None:
        with self._lock:
            for entry in self._readers.values():
                self._drop(entry)
            self._readers.clear()
