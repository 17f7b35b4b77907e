"""Event motion mask: (narrow- | narrow+) | (wide- & wide+) on tiny grids."""

import numpy as np
import pytest

from teto_ros.events.buffer import EventBuffer
from teto_ros.events.mask import (
    activation_map,
    causal_center,
    motion_mask,
    motion_mask_at,
    motion_mask_causal,
)
from teto_ros.events.stack import RepresentationError
from teto_ros.events.types import make_events


def _ev(xs, ts, y=0):
    return make_events(xs, [y] * len(xs), [1] * len(xs), ts)


def test_activation_map():
    m = activation_map(make_events([0, 2, 2], [1, 0, 0], [1, 0, 1], [1, 2, 3]), 3, 2)
    np.testing.assert_array_equal(m, [[False, False, True], [True, False, False]])


def test_union_intersection_hand_computed():
    # 1x8 sensor, n_wide = 4, n_narrow = 1.
    before = _ev([0, 1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 6])  # wide-: x 2,3,4,5 ; narrow-: x 5
    after = _ev([6, 2, 3, 7, 0, 1], [7, 8, 9, 10, 11, 12])  # wide+: x 6,2,3,7 ; narrow+: x 6
    mask, parts = motion_mask(before, after, 8, 1, n_wide=4, n_narrow=1, return_parts=True)
    np.testing.assert_array_equal(parts["wide_before"][0], [0, 0, 1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(parts["wide_after"][0], [0, 0, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(parts["narrow_before"][0], [0, 0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(parts["narrow_after"][0], [0, 0, 0, 0, 0, 0, 1, 0])
    # (narrow) x 5, 6 ; (wide- & wide+) x 2, 3 ; x 0,1 too old/late, 4 and 7 one-sided
    np.testing.assert_array_equal(mask[0], [0, 0, 1, 1, 0, 1, 1, 0])
    assert mask.dtype == bool and mask.shape == (1, 8)


def test_time_split_form_and_at():
    ev = np.concatenate([_ev([0, 1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 6]),
                         _ev([6, 2, 3, 7, 0, 1], [7, 8, 9, 10, 11, 12])])
    exp = motion_mask(ev[:6], ev[6:], 8, 1, n_wide=4, n_narrow=1)
    np.testing.assert_array_equal(motion_mask(ev, 6, 8, 1, n_wide=4, n_narrow=1), exp)
    np.testing.assert_array_equal(motion_mask_at(ev, 6, 8, 1, n_wide=4, n_narrow=1), exp)
    buf = EventBuffer(100)
    buf.append(ev)
    np.testing.assert_array_equal(motion_mask_at(buf, 6, 8, 1, n_wide=4, n_narrow=1), exp)


def test_2d_grid_and_short_windows():
    before = make_events([0, 1], [0, 1], [1, 0], [1, 2])
    after = make_events([1], [1], [1], [3])
    m = motion_mask(before, after, 2, 2, n_wide=10, n_narrow=0)
    np.testing.assert_array_equal(m, [[False, False], [False, True]])
    m = motion_mask(before, after[:0], 2, 2, n_wide=10, n_narrow=1)  # nothing after: narrow- only
    np.testing.assert_array_equal(m, [[False, False], [False, True]])
    m = motion_mask(before[:0], after[:0], 2, 2)
    assert m.shape == (2, 2) and not m.any()


def test_causal_variant_equals_offline_at_delayed_center():
    rng = np.random.default_rng(1)
    n = 300
    ev = make_events(rng.integers(0, 16, n), rng.integers(0, 8, n), rng.integers(0, 2, n),
                     np.arange(n) * 5)
    buf = EventBuffer(1000)
    buf.append(ev)
    mask, t_c = motion_mask_causal(buf, 16, 8, n_wide=50, n_narrow=5)
    assert t_c == int(ev["t"][n - 51]) == causal_center(ev, 50)
    np.testing.assert_array_equal(mask, motion_mask(ev[:n - 50], ev[n - 50:], 16, 8, 50, 5))
    m2, t2 = motion_mask_causal(ev, 16, 8, n_wide=50, n_narrow=5)
    assert t2 == t_c and np.array_equal(m2, mask)
    # too few events: centre is the middle event; none: empty mask, None
    m3, t3 = motion_mask_causal(ev[:11], 16, 8, n_wide=50, n_narrow=5)
    assert t3 == int(ev["t"][5])
    m4, t4 = motion_mask_causal(ev[:0], 16, 8)
    assert t4 is None and not m4.any()


def test_errors():
    with pytest.raises(RepresentationError, match="events_after"):
        motion_mask(_ev([0], [1]), _ev([9], [2]), 8, 1)
    with pytest.raises(RepresentationError, match="structured"):
        motion_mask(np.zeros(3), _ev([0], [2]), 8, 1)
