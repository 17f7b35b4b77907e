"""image_downsample: images at 1/f of the sensor resolution with flow scaled to match, and the
one-line warning about large images over an untuned DDS transport (issue 10, item 14)."""

from __future__ import annotations

import numpy as np
import pytest

from support.contract import H, ListSink, W, sample_output

from teto_ros.contract.downsample import (
    check_downsample,
    downsample_flow,
    downsample_mask,
    downsample_rgb,
    downsampled_size,
    transport_warning,
)
from teto_ros.contract.messages import RosbagsFactory, cloud_to_records, image_to_array
from teto_ros.contract.output import encode_output


def test_flow_blocks_are_averaged_and_scaled_by_the_factor():
    flow = np.zeros((4, 6, 2), np.float32)
    flow[:2, :2] = [4.0, -2.0]  # block (0, 0): uniform motion of (4, -2) sensor px
    flow[0, 2], flow[1, 3] = [8.0, 0.0], [0.0, 8.0]  # block (0, 1): mean (2, 2)
    flow[2:, 4:, 1] = [[1.0, 2.0], [3.0, 6.0]]  # block (1, 2): mean dy 3
    out = downsample_flow(flow, 2)
    assert out.shape == (2, 3, 2) and out.dtype == np.float32
    # in pixels of the half-size image: a uniform (4, -2) sensor-px motion is (2, -1)
    assert out[0, 0].tolist() == [2.0, -1.0] and out[0, 1].tolist() == [1.0, 1.0]
    assert out[1, 2].tolist() == [0.0, 1.5] and out[1, 0].tolist() == [0.0, 0.0]
    # a uniform field stays uniform, divided by f, at every factor
    uni = np.broadcast_to(np.float32([3.0, -1.0]), (480, 640, 2))
    for f in (1, 2, 4):
        d = downsample_flow(uni, f)
        assert d.shape == (480 // f, 640 // f, 2)
        assert np.array_equal(d, np.broadcast_to(np.float32([3.0 / f, -1.0 / f]), d.shape))


def test_sizes_that_the_factor_does_not_divide_lose_the_last_rows_and_columns():
    flow = np.arange(5 * 7 * 2, dtype=np.float32).reshape(5, 7, 2)
    out = downsample_flow(flow, 2)
    assert out.shape == (2, 3, 2)
    assert out[1, 2].tolist() == (flow[2:4, 4:6].mean(axis=(0, 1)) / 2).tolist()
    assert downsampled_size(346, 260, 4) == (86, 65)
    assert downsampled_size(3, 2, 4) == (1, 1)  # never zero pixels
    assert downsample_flow(np.ones((2, 3, 2), np.float32), 4).shape == (1, 1, 2)


def test_rgb_is_the_rounded_block_mean_and_the_mask_is_any():
    img = np.zeros((2, 4, 3), np.uint8)
    img[:, :2, 0] = [[0, 1], [1, 1]]  # mean 0.75 -> 1
    img[:, :2, 1] = [[0, 0], [1, 1]]  # mean 0.5 -> 1 (half up)
    img[:, :2, 2] = [[0, 0], [0, 1]]  # mean 0.25 -> 0
    img[:, 2:] = 255
    out = downsample_rgb(img, 2)
    assert out.dtype == np.uint8 and out.tolist() == [[[1, 1, 0], [255, 255, 255]]]
    mask = np.zeros((4, 4), bool)
    mask[3, 0] = True
    assert downsample_mask(mask, 2).tolist() == [[False, False], [True, False]]
    for a in (img, mask, np.ones((4, 4, 2), np.float32)):
        assert (downsample_rgb if a.dtype == np.uint8 else downsample_flow
                if a.ndim == 3 else downsample_mask)(a, 1) is a  # f = 1: untouched, no copy


def test_factor_is_checked():
    assert [check_downsample(f) for f in (1, 2, 4)] == [1, 2, 4]
    for bad in (0, 3, 8, True, 2.0, "2"):
        with pytest.raises(ValueError, match="'image_downsample' must be one of 1, 2, 4"):
            check_downsample(bad)


def test_encode_output_sends_every_image_at_the_reduced_size():
    out = sample_output()
    full = ListSink(RosbagsFactory(), images_as_cdr=False)
    encode_output(out, full)
    half = ListSink(RosbagsFactory(), images_as_cdr=False)
    half.downsample = 2
    encode_output(out, half)
    msgs = {name: m for name, _, m in half.sent}
    assert [n for n, _, _ in half.sent] == [n for n, _, _ in full.sent]
    flow = image_to_array(msgs["flow"])
    assert flow.shape == (H // 2, W // 2, 2)
    assert np.allclose(flow, out.flow.reshape(H // 2, 2, W // 2, 2, 2).mean(axis=(1, 3)) / 2)
    for name in ("flow_viz", "event_frame", "tracks_viz"):
        m = msgs[name]
        assert (m.width, m.height, m.step) == (W // 2, H // 2, 3 * (W // 2)), name
    m = image_to_array(msgs["motion_mask"])
    assert np.array_equal(m == 255, out.mask.reshape(H // 2, 2, W // 2, 2).any(axis=(1, 3)))
    # tracks stay in sensor pixels
    fm = {name: m for name, _, m in full.sent}
    assert np.array_equal(cloud_to_records(msgs["tracks"]), cloud_to_records(fm["tracks"]))


FASTDDS_LINE = "more than Fast DDS's default 512 KB shared-memory segment"


def test_transport_warning_only_for_large_images_without_a_profile():
    w = transport_warning(640, 480, 1, env={})
    assert w is not None and "\n" not in w
    assert w.startswith("~/flow at 640x480 is 2.5 MB per output, " + FASTDDS_LINE)
    assert "FASTDDS_DEFAULT_PROFILES_FILE=" in w and "fastdds_shm.xml" in w
    assert "image_downsample:=4" in w and "compressed image transport" in w
    # 320x240 at f = 2 is 0.6 MB, still too large; f = 4 (153.6 kB) fits
    assert "~/flow at 320x240" in transport_warning(640, 480, 2, env={})
    assert transport_warning(640, 480, 4, env={}) is None
    assert transport_warning(240, 180, 1, env={}) is None  # 345.6 kB
    for env in ({"FASTDDS_DEFAULT_PROFILES_FILE": "/x/fastdds_shm.xml"},
                {"FASTRTPS_DEFAULT_PROFILES_FILE": "/x.xml",
                 "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"},
                {"RMW_IMPLEMENTATION": "rmw_connextdds"},
                {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp", "CYCLONEDDS_URI": "file:///c.xml"}):
        assert transport_warning(1280, 720, 1, env=env) is None, env
    cy = transport_warning(640, 480, 4, env={"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert "Cyclone DDS's untuned UDP" in cy and "a larger image_downsample" in cy
