"""How many of a session's frames are marked deleted, for SessionPublic, without opening its frames.

The deleted set is derived by replaying the session's `delete` / `restore` events (drivelab.core.recording);
only events.dlrec is read (a SessionReader would CRC-check every frame), and the count is remembered per
session until that file or the frame count changes, so listing sessions reads nothing new after the first
time. Blocking (a file read on a miss): call it from a thread.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from pathlib import Path

from drivelab.core import recording as rec

_CACHE_SIZE = 4096
_cache: OrderedDict[str, tuple[tuple[int, int, int], int]] = OrderedDict()  # path -> (key, count)
_lock = threading.Lock()


def deleted_count(path: str | os.PathLike[str], frame_count: int) -> int:
    """Frames of the session at `path` (of its first `frame_count`) that deletion marks cover; 0 when the
    session's files cannot be read (a trashed session whose folder is gone)."""
    p = Path(path)
    try:
        st = os.stat(p / rec.EVENTS_FILE)
        key = (st.st_size, st.st_mtime_ns, frame_count)
    except FileNotFoundError:
        key = (-1, -1, frame_count)
    with _lock:
        hit = _cache.get(str(p))
        if hit is not None and hit[0] == key:
            _cache.move_to_end(str(p))
            return hit[1]
    try:
        events = rec.read_events(p) if key[0] >= 0 else []
        count = len(rec.replay_deleted(events, frame_count, rec.read_v1_deleted(p)))
    except (OSError, rec.RecordingError):
        return 0
    with _lock:
        _cache[str(p)] = (key, count)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return count
