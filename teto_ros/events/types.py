"""Array layouts shared by every part of the event core.

Decoded CD events are one structured numpy array in stream order:

    x: uint16 column, y: uint16 row, polarity: uint8 (1 = ON, 0 = OFF), t: int64 ns

Trigger (external) events are kept apart:

    t: int64 ns, channel: uint8, edge: uint8 (1 = rising, 0 = falling)
"""

from __future__ import annotations

import numpy as np

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("polarity", "u1"), ("t", "<i8")])
TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("channel", "u1"), ("edge", "u1")])


def empty_events(n: int = 0) -> np.ndarray:
    """An event array of length ``n`` (zero-filled)."""
    return np.zeros(n, dtype=EVENT_DTYPE)


def empty_triggers(n: int = 0) -> np.ndarray:
    """A trigger array (TRIGGER_DTYPE) of length ``n`` (zero-filled)."""
    return np.zeros(n, dtype=TRIGGER_DTYPE)


def make_events(x, y, polarity, t) -> np.ndarray:
    """Build an event array from four equally long sequences."""
    x = np.asarray(x)
    n = x.shape[0]
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"] = x
    ev["y"] = y
    ev["polarity"] = polarity
    ev["t"] = t
    return ev
