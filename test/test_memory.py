"""Flat memory in long realtime runs (issue 25, item 8): what bench/soak.py found growing, each shown in isolation.

No timing, no sleeps: resident memory is read from /proc/self/statm before and after."""

from __future__ import annotations

import os

import numpy as np

from vslam_control.ros.buffers import resident_zeros

PAGE = os.sysconf('SC_PAGE_SIZE')


def rss_bytes() -> int:
    with open('/proc/self/statm') as fh:
        return int(fh.read().split()[1]) * PAGE


def test_resident_zeros_is_resident_when_made_so_filling_it_does_not_grow_the_process():
    """The simulator's tick ring: filling an ``np.zeros`` buffer one entry at a time grew the process by the whole
    buffer (its pages are mapped on first write); a ``resident_zeros`` buffer is resident when made and filling it
    adds nothing. 32 MB, so that the allocator's own noise (kB) cannot pass or fail it."""
    n = 4_000_000                              # 32 MB of float64

    def growth_while_filling(buf) -> int:
        before = rss_bytes()
        buf[::PAGE // buf.itemsize] = 1.0      # one write per page, as a ring filled tick by tick does
        return rss_bytes() - before

    lazy = np.zeros(n)
    assert growth_while_filling(lazy) > 0.9 * lazy.nbytes     # the control: the growth this fix removes
    del lazy
    before = rss_bytes()
    ring = resident_zeros(n)
    assert rss_bytes() - before > 0.9 * ring.nbytes            # resident at once ...
    assert growth_while_filling(ring) < 0.02 * ring.nbytes     # ... so filling it costs nothing more
    assert not ring[1:PAGE // 8].any() and ring.dtype == float
    assert resident_zeros(3, dtype=np.int64).dtype == np.int64

