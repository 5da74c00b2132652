"""A small cache of open SessionReaders for the REST API (opening one CRC-checks the whole session)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

from car_agent.recording import SessionReader


class SessionReaders:
    """Up to `size` open readers, least recently used closed first; refreshed on every use."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._readers: OrderedDict[str, SessionReader] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, path: str | Path) -> SessionReader:
        """An open reader of the session at path, up to date with every frame synced so far."""
        key = str(path)
        with self._lock:
            reader = self._readers.pop(key, None)
            if reader is None:
                reader = SessionReader(path)
            else:
                reader.refresh()
            self._readers[key] = reader
            while len(self._readers) > self.size:
                self._readers.popitem(last=False)[1].close()
            return reader

    def forget(self, path: str | Path) -> None:
        """Close the reader of path (before the folder moves)."""
        with self._lock:
            reader = self._readers.pop(str(path), None)
        if reader is not None:
            reader.close()

    def close(self) -> None:
        with self._lock:
            for reader in self._readers.values():
                reader.close()
            self._readers.clear()
