"""Synthetic pairs in the runtime event representation (``SyntheticDataset(stacks="events")``)."""

import numpy as np
import pytest

from teto_ros.events.stack import stack_sizes
from teto_ros.train.synthetic import SyntheticDataset


def _shift_peak(a: np.ndarray, b: np.ndarray, r: int = 6) -> tuple[int, int]:
    """(dx, dy) maximising sum a(x, y) * b(x + dx, y + dy) over |dx|, |dy| <= r (interior)."""
    h, w = a.shape
    best, arg = -np.inf, (0, 0)
    core = a[r : h - r, r : w - r]
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            s = float((core * b[r + dy : h - r + dy, r + dx : w - r + dx]).sum())
            if s > best:
                best, arg = s, (dx, dy)
    return arg


def test_event_stacks_have_the_runtime_layout():
    ds = SyntheticDataset(length=4, T=2, crop_hw=(64, 64), bins=10, max_speed=3.0, seed=3,
                          stacks="events", events_per_px=(0.5, 0.5))
    s = ds[1]
    st = s.stacks.numpy()
    assert st.shape == (2, 10, 64, 64)
    n = int(round(0.5 * 64 * 64))
    assert np.array_equal(st, np.round(st))  # integer polarity sums
    sizes = stack_sizes(n, 10)
    for k in range(2):
        mass = np.abs(st[k]).sum(axis=(1, 2))
        assert np.all(mass <= np.asarray(sizes) + 1e-6)  # channel c: the newest sizes[c] events
        assert np.all(np.diff(mass) >= 0)  # nested: older channels hold more
        assert mass[-1] > 0.5 * n  # a full stack (history before frame 0)
    # ~ the bench's sparsity at this N (it has 17-18 % of the pixels non-zero at 0.2 / px)
    assert 0.1 < (st[1, -1] != 0).mean() < 0.9
    # the flow target is the exact motion, as in the brightness mode
    ref = SyntheticDataset(length=4, T=2, crop_hw=(64, 64), bins=10, max_speed=3.0, seed=3)[1]
    assert np.array_equal(s.gt["flow"].numpy(), ref.gt["flow"].numpy())


@pytest.mark.parametrize("texture,i", [("smooth", 0), ("smooth", 1), ("smooth", 2), ("sim", 0),
                                       ("sim", 1)])
def test_event_stacks_move_with_the_texture(texture, i):
    # the stack at frame 1 is the stack at frame 0 shifted by the background velocity
    ds = SyntheticDataset(length=4, T=2, crop_hw=(96, 96), bins=10, max_speed=4.0, seed=11,
                          stacks="events", events_per_px=(0.6, 0.6), texture=texture)
    s = ds[i]
    st = s.stacks.numpy()
    dx, dy = _shift_peak(st[0, -1], st[1, -1])
    vx, vy = s.meta["v_bg"]
    assert abs(dx - vx) <= 1.0 and abs(dy - vy) <= 1.0, ((dx, dy), (vx, vy))


def test_bad_stack_kind_is_refused():
    with pytest.raises(ValueError, match="stacks must be"):
        SyntheticDataset(stacks="frames")
    with pytest.raises(ValueError, match="events_per_px"):
        SyntheticDataset(stacks="events", events_per_px=(0.0, 1.0))
    with pytest.raises(ValueError, match="texture must be"):
        SyntheticDataset(texture="photo")
    with pytest.raises(ValueError, match="contrast must be"):
        SyntheticDataset(contrast=(0.5, 1.5))


def test_contrast_scales_the_texture_about_its_mean():
    # the same clips at full and at 0.2 contrast: same motion, luminance spread x 0.2
    kw = dict(length=4, T=2, crop_hw=(64, 64), bins=10, max_speed=3.0, seed=4, stacks="events",
              events_per_px=(0.3, 0.3), texture="sim")
    full = SyntheticDataset(**kw)
    faint = SyntheticDataset(**kw, contrast=(0.2, 0.2))
    for i in range(2):
        a, b = full[i], faint[i]
        assert np.array_equal(a.gt["flow"].numpy(), b.gt["flow"].numpy())
        rgb_a, rgb_b = a.rgb.numpy(), b.rgb.numpy()
        assert rgb_b.std() == pytest.approx(0.2 * rgb_a.std(), rel=0.1)
