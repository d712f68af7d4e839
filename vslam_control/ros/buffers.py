"""Buffers of a long realtime run whose memory is resident from the start (issue 25, item 8).

A large numpy buffer from ``np.zeros`` is mapped lazily: the kernel hands out a page of it on its first write, so a
ring that is filled a tick at a time grows the process's resident memory for as long as it takes to fill it once
(the simulator's 100,000-tick percentile ring: 1.6 MB over 100 to 500 s of a realtime run, +10 to +15 MB/h in a
300 s soak). A realtime loop should neither grow nor take page faults on its critical path, so such buffers are
written once when they are made (as ros2_control's realtime loops lock and pre-fault their memory).
"""

from __future__ import annotations

import numpy as np


def resident_zeros(shape, dtype=float) -> np.ndarray:
    """``np.zeros(shape, dtype)`` with every page written now, so it is resident before the loop starts."""
    out = np.empty(shape, dtype=dtype)
    out.fill(0)
    return out
