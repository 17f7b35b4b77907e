"""The TETO event motion mask (paper appendix "Event motion mask construction").

At a time t, four event windows are turned into binary activation maps ("did any event
fire at this pixel"):

- wide-   : the ``n_wide``   (10 000) most recent events with ``t_e <= t``
- wide+   : the ``n_wide``   first events with ``t_e > t``
- narrow- : the ``n_narrow`` (1 000) most recent events with ``t_e <= t``
- narrow+ : the ``n_narrow`` first events with ``t_e > t``

    mask = (narrow- | narrow+) | (wide- & wide+)

so pixels that fired right at the frame boundary are kept from either side, and the wide
windows keep only regions active on both sides (persistent motion), dropping one-sided
noise. Windows that are shorter (few events) are used as they are.

Causal (live) variant
---------------------
A live node only has events up to its newest event ``t_last``: the after-windows at
``t_last`` would be empty. :func:`motion_mask_causal` therefore computes the same mask at a
*delayed* centre ``t_c``: the time of the event ``n_wide + 1`` from the newest, i.e.
``t_c = t_last - (span of the newest n_wide events)``. At ``t_c`` the after-windows are
(complete up to events sharing ``t_c``'s timestamp) already in the buffer, so the result
equals the offline mask at ``t_c`` exactly; the delay adapts to the event rate (10 000
events are 1 ms at 10 Mev/s). Callers stamp the mask with ``t_c``, not with ``t_last``.
"""

from __future__ import annotations

import bisect

import numpy as np

from teto_ros.events.stack import RepresentationError, _check_events, _check_geometry, pixel_index

_WB, _WA, _NB, _NA = 1, 2, 4, 8


def activation_map(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(H, W)`` bool: True where at least one of ``events`` fired."""
    width, height = _check_geometry(width, height, "activation_map")
    m = np.zeros(width * height, dtype=bool)
    m[pixel_index(events, width, height, "activation_map")] = True
    return m.reshape(height, width)


def _split_at(events: np.ndarray, t_ns: int) -> int:
    times = events["t"]  # bisect reads O(log n) elements; np.searchsorted would copy the field
    return bisect.bisect_right(times, int(t_ns))


def motion_mask(
    events_before: np.ndarray,
    events_after,
    width: int,
    height: int,
    n_wide: int = 10_000,
    n_narrow: int = 1_000,
    return_parts: bool = False,
):
    """The event motion mask ``(H, W)`` bool.

    Two call forms:

    - ``motion_mask(events_before, events_after, width, height, ...)``: the events before t
      (oldest first; the last ``n_wide`` are used) and after t (the first ``n_wide``);
    - ``motion_mask(events, t_ns, width, height, ...)`` (the ARCHITECTURE.md form): one
      time-sorted array containing events on both sides of ``t_ns``; split at ``t <= t_ns``.

    ``return_parts=True`` returns ``(mask, parts)`` with the four activation maps
    ``parts["wide_before"|"wide_after"|"narrow_before"|"narrow_after"]``.
    """
    what = "motion_mask"
    width, height = _check_geometry(width, height, what)
    _check_events(events_before, what)
    if isinstance(events_after, (int, np.integer)):
        i = _split_at(events_before, events_after)
        events_before, events_after = events_before[:i], events_before[i:]
    else:
        _check_events(events_after, what)
    n_wide, n_narrow = int(n_wide), int(n_narrow)
    if n_wide < 0 or n_narrow < 0:
        raise RepresentationError(f"{what}: window sizes must be >= 0, got n_wide={n_wide}, "
                                  f"n_narrow={n_narrow}")
    flags = np.zeros(width * height, dtype=np.uint8)
    nb = events_before.shape[0]
    for ev, bit, label in (
        (events_before[max(0, nb - n_wide):], _WB, "events_before"),
        (events_after[:n_wide], _WA, "events_after"),
        (events_before[max(0, nb - n_narrow):], _NB, "events_before"),
        (events_after[:n_narrow], _NA, "events_after"),
    ):
        if ev.shape[0]:
            flags[pixel_index(ev, width, height, f"{what} ({label})")] |= bit
    both = flags & (_WB | _WA)
    mask = both == (_WB | _WA)
    mask |= flags >= _NB
    mask = mask.reshape(height, width)
    if not return_parts:
        return mask
    parts = {
        name: ((flags & bit) != 0).reshape(height, width)
        for name, bit in (("wide_before", _WB), ("wide_after", _WA), ("narrow_before", _NB),
                          ("narrow_after", _NA))
    }
    return mask, parts


def _windows(source, t_ns: int, n: int):
    if hasattr(source, "window_before") and hasattr(source, "window_after"):
        return source.window_before(t_ns, n), source.window_after(t_ns, n)
    _check_events(source, "motion_mask_at")
    i = _split_at(source, t_ns)
    return source[max(0, i - n):i], source[i:i + n]


def motion_mask_at(
    source,
    t_ns: int,
    width: int,
    height: int,
    n_wide: int = 10_000,
    n_narrow: int = 1_000,
    return_parts: bool = False,
):
    """The motion mask at ``t_ns`` from an :class:`~teto_ros.events.buffer.EventBuffer`
    (or anything with ``window_before``/``window_after``) or a time-sorted event array."""
    before, after = _windows(source, t_ns, max(int(n_wide), int(n_narrow)))
    return motion_mask(before, after, width, height, n_wide, n_narrow, return_parts)


def causal_center(source, n_wide: int = 10_000) -> int | None:
    """The delayed centre time ``t_c`` used by :func:`motion_mask_causal` (None: too few events).

    ``t_c`` = time of the event ``n_wide + 1`` from the newest: every event up to ``n_wide``
    after it is already held. Needs at least ``n_wide + 1`` events.
    """
    ev = (source.latest(int(n_wide) + 1) if hasattr(source, "latest")
          else source[-(int(n_wide) + 1):])
    if ev.shape[0] < int(n_wide) + 1:
        return None
    return int(ev["t"][0])


def motion_mask_causal(
    source,
    width: int,
    height: int,
    n_wide: int = 10_000,
    n_narrow: int = 1_000,
):
    """Live variant: ``(mask, t_c)`` = the offline mask at the delayed centre ``t_c``.

    ``t_c`` is :func:`causal_center` (``t_last`` minus the span of the newest ``n_wide``
    events). With too few events (``<= n_wide``) the centre is the middle event and the
    windows are what there is; with no events the mask is empty and ``t_c`` None.
    """
    t_c = causal_center(source, n_wide)
    if t_c is None:
        ev = source.latest(int(n_wide)) if hasattr(source, "latest") else source[-int(n_wide):]
        if ev.shape[0] == 0:
            return np.zeros((int(height), int(width)), dtype=bool), None
        t_c = int(ev["t"][(ev.shape[0] - 1) // 2])
    return motion_mask_at(source, t_c, width, height, n_wide, n_narrow), t_c
