"""A first-in first-out backlog for a worker that is slower than its stream: memory first, then disk.

Drones send images faster than a CPU segments or matches them; an inspection needs every image, not the freshest.
:class:`Backlog` keeps up to ``memory_items`` items in memory; beyond that each item is written (by the caller's
``dump``) to a file in a spool folder, up to ``spool_bytes``; only beyond that is an item refused, and counted.
Order is kept: once the spool holds items, new ones go behind them on disk until it has drained. Thread-safe
(one thread puts, another takes).
"""

from __future__ import annotations

import collections
import shutil
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any


class Backlog:
    """See the module doc. ``dump(item) -> bytes`` and ``load(bytes) -> item`` are only called for spooled items."""

    def __init__(self, memory_items: int, spool_bytes: int = 0, spool_dir: str | Path | None = None,
                 dump: Callable[[Any], bytes] | None = None, load: Callable[[bytes], Any] | None = None,
                 name: str = "backlog") -> None:
        if memory_items < 1:
            raise ValueError(f"memory_items must be >= 1, got {memory_items}")
        if spool_bytes > 0 and (dump is None or load is None):
            raise ValueError("a spool needs dump and load")
        self.memory_items, self.spool_bytes = int(memory_items), int(max(spool_bytes, 0))
        self._dump, self._load = dump, load
        self._mem: collections.deque = collections.deque()
        self._disk: collections.deque = collections.deque()   # (path, size), oldest first
        self._disk_bytes = 0
        self._seq = 0
        self._lock = threading.Lock()
        self._root = Path(spool_dir) if spool_dir else None
        self._own_root = False
        self._name = name
        self.dropped = 0       # refused: memory and spool full
        self.spooled = 0       # ever written to disk
        self.peak = 0          # most items waiting at once

    def _spool_folder(self) -> Path:
        if self._root is None:
            self._root = Path(tempfile.mkdtemp(prefix=f"wing_inspection_{self._name}_"))
            self._own_root = True
        self._root.mkdir(parents=True, exist_ok=True)
        return self._root

    def put(self, item: Any) -> bool:
        """Queue ``item``; False (and counted in :attr:`dropped`) when memory and spool are full."""
        with self._lock:
            if not self._disk and len(self._mem) < self.memory_items:
                self._mem.append(item)
            else:
                if self.spool_bytes <= 0:
                    self.dropped += 1
                    return False
                data = self._dump(item)
                if self._disk_bytes + len(data) > self.spool_bytes:
                    self.dropped += 1
                    return False
                path = self._spool_folder() / f"{self._seq:012d}.bin"
                self._seq += 1
                try:
                    path.write_bytes(data)
                except OSError:
                    self.dropped += 1
                    return False
                self._disk.append((path, len(data)))
                self._disk_bytes += len(data)
                self.spooled += 1
            self.peak = max(self.peak, len(self._mem) + len(self._disk))
            return True

    def get(self) -> Any | None:
        """The oldest item, or None when empty. A spooled file that cannot be read back is counted as dropped."""
        with self._lock:
            while True:
                if self._mem:
                    return self._mem.popleft()
                if not self._disk:
                    return None
                path, size = self._disk.popleft()
                self._disk_bytes -= size
                try:
                    item = self._load(path.read_bytes())
                except (OSError, ValueError, RuntimeError):  # a lost file costs that item only
                    self.dropped += 1
                    continue
                finally:
                    path.unlink(missing_ok=True)
                return item

    def __len__(self) -> int:
        with self._lock:
            return len(self._mem) + len(self._disk)

    @property
    def on_disk(self) -> int:
        with self._lock:
            return len(self._disk)

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"waiting": len(self._mem) + len(self._disk), "on_disk": len(self._disk), "spooled": self.spooled,
                    "dropped": self.dropped, "peak": self.peak}

    def close(self) -> None:
        """Remove the spool files (and the folder when the backlog made it)."""
        with self._lock:
            for path, _ in self._disk:
                path.unlink(missing_ok=True)
            self._disk.clear()
            self._disk_bytes = 0
            if self._own_root and self._root is not None:
                shutil.rmtree(self._root, ignore_errors=True)
