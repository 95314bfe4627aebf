"""The per-stage peak-memory meter of the pipeline report."""

from __future__ import annotations

import numpy as np

from wing_inspection.profiling import PeakMemory, rss_mib


def test_peak_memory_sees_a_transient_allocation():
    meter = PeakMemory(interval_s=0.01)
    try:
        base = meter.take()
        block = np.ones(300 * 2**20 // 8)   # 300 MiB, touched
        block.sum()
        del block
        peak = meter.take()
        assert peak > base + 250, (base, peak)
        assert meter.take() < peak - 200     # the next stage starts from what is resident now
        assert abs(rss_mib() - meter.take()) < 100
    finally:
        meter.close()
