"""The teto backend's stack layout copy (``channels_first``) equals numpy's transpose copy."""

import numpy as np
import pytest

from teto_ros.motion.teto_backend import channels_first


@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 5, 2), (7, 9, 10), (13, 4, 1), (720, 16, 10)])
def test_channels_first_equals_the_transpose_copy(shape):
    rng = np.random.default_rng(sum(shape))
    stack = rng.standard_normal(shape).astype(np.float32)
    got = channels_first(stack)
    want = np.ascontiguousarray(stack.transpose(2, 0, 1))
    assert got.flags.c_contiguous and got.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    # a non-contiguous view (every other column) is copied the same way
    view = stack[:, ::2]
    np.testing.assert_array_equal(channels_first(view),
                                  np.ascontiguousarray(view.transpose(2, 0, 1)))


def test_channels_first_refuses_a_2d_array():
    with pytest.raises(ValueError, match=r"\(H, W, C\)"):
        channels_first(np.zeros((4, 4), np.float32))
