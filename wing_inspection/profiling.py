"""Peak resident memory per stage: a sampler thread reading ``/proc/self/statm`` (Linux), else ru_maxrss."""

from __future__ import annotations

import os
import resource
import threading


def rss_mib() -> float:
    """Resident set size of this process now (MiB)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class PeakMemory:
    """``take()`` returns the peak RSS (MiB) since the previous ``take()`` (or the start)."""

    def __init__(self, interval_s: float = 0.05) -> None:
        self.interval_s = interval_s
        self._peak = rss_mib()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="peak_memory", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            now = rss_mib()
            with self._lock:
                self._peak = max(self._peak, now)

    def take(self) -> float:
        now = rss_mib()
        with self._lock:
            peak, self._peak = max(self._peak, now), now
        return round(peak, 1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
