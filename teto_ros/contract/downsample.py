"""Output images at reduced resolution (``image_downsample``) and the large-image transport check.

A 640x480 ``~/flow`` is 2.4 MB per output (1280x720: 7.4 MB). Over a DDS transport that is
not set up for it (Fast DDS without the project's profile: a 512 KB shared-memory segment,
else 64 KB UDP datagrams) each image is fragmented; a best-effort subscriber such as
``ros2 topic hz`` then sees a fraction of them and the node's event packets are lost in the
same traffic. ``image_downsample`` f (1, 2 or 4) publishes every image topic at 1/f of the
sensor resolution (f^2 fewer bytes):

- the output pixel ``(i, j)`` covers the sensor pixels ``[f i, f i + f) x [f j, f j + f)``;
  a width or height that f does not divide loses its last ``W mod f`` columns / ``H mod f``
  rows (so the scale is exactly 1/f on both axes);
- ``~/flow``: the mean flow of the block, divided by f (pixels of the published image);
- ``~/flow_viz``, ``~/event_frame``, ``~/tracks_viz``: the mean colour of the block, rounded;
- ``~/motion_mask``: 255 where any pixel of the block moves.

``~/tracks`` and ``~/tracks_markers`` stay in sensor pixels. ROS-free (numpy only).
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

__all__ = ["DOWNSAMPLE_FACTORS", "check_downsample", "downsampled_size", "flow_bytes",
           "downsample_flow", "downsample_rgb", "downsample_mask", "transport_warning"]

#: the allowed values of ``image_downsample``
DOWNSAMPLE_FACTORS = (1, 2, 4)

#: bytes above which an image sample does not fit Fast DDS's default shared-memory segment
FASTDDS_DEFAULT_SEGMENT = 512 * 1024
#: bytes above which a sample is fragmented over UDP (one datagram)
UDP_DATAGRAM = 64 * 1024


def check_downsample(value: object) -> int:
    """The factor ``value`` as an int, or ValueError naming the parameter and the choices.

    Args:
        value: the parameter value.

    Returns:
        1, 2 or 4.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
            or int(value) not in DOWNSAMPLE_FACTORS:
        raise ValueError(f"parameter 'image_downsample' must be one of "
                         f"{', '.join(map(str, DOWNSAMPLE_FACTORS))}, got {value!r}")
    return int(value)


def _factor(f: int, h: int, w: int) -> int:
    """The factor actually used: f, but at most the image's smaller side (never 0 pixels)."""
    return max(1, min(int(f), int(h), int(w)))


def downsampled_size(width: int, height: int, factor: int) -> tuple[int, int]:
    """``(width, height)`` of the published images at ``factor``.

    Args:
        width: sensor width.
        height: sensor height.
        factor: ``image_downsample``.

    Returns:
        ``(width // f, height // f)`` (f limited to the smaller side).
    """
    f = _factor(factor, height, width)
    return int(width) // f, int(height) // f


def flow_bytes(width: int, height: int, factor: int) -> int:
    """Bytes of the pixels of one ``~/flow`` (32FC2) at ``factor``.

    Args:
        width: sensor width.
        height: sensor height.
        factor: ``image_downsample``.

    Returns:
        8 bytes per published pixel.
    """
    w, h = downsampled_size(width, height, factor)
    return w * h * 8


def _reduce(a: np.ndarray, factor: int, reducer) -> np.ndarray:
    """``reducer(blocks, f)`` over the (H // f, f, W // f, f, ...) view of the whole f x f
    blocks of ``a``; ``a`` itself when f is 1."""
    a = np.asarray(a)
    f = _factor(factor, a.shape[0], a.shape[1])
    if f == 1:
        return a
    h, w = a.shape[0] // f, a.shape[1] // f
    return reducer(a[:h * f, :w * f].reshape((h, f, w, f) + a.shape[2:]), f)


def _mean_flow(blocks: np.ndarray, f: int) -> np.ndarray:
    out = blocks.astype(np.float32, copy=False).mean(axis=(1, 3), dtype=np.float32)
    out /= np.float32(f)
    return out


def _mean_rgb(blocks: np.ndarray, f: int) -> np.ndarray:
    s = blocks.sum(axis=(1, 3), dtype=np.uint32)
    return ((s + (f * f) // 2) // (f * f)).astype(np.uint8)


def _any(blocks: np.ndarray, f: int) -> np.ndarray:
    return blocks.astype(bool, copy=False).any(axis=(1, 3))


def downsample_flow(flow: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, 2) flow in sensor pixels -> (H // f, W // f, 2) float32 in output pixels.

    Args:
        flow: the step flow (dx, dy).
        factor: ``image_downsample``.

    Returns:
        The block means divided by f (``flow`` itself when f is 1).
    """
    return _reduce(flow, factor, _mean_flow)


def downsample_rgb(img: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, C) uint8 -> (H // f, W // f, C) uint8 block means, rounded half up.

    Args:
        img: the image.
        factor: ``image_downsample``.

    Returns:
        The smaller image (``img`` itself when f is 1).
    """
    return _reduce(img, factor, _mean_rgb)


def downsample_mask(mask: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) bool -> (H // f, W // f) bool: True where any pixel of the block is.

    Args:
        mask: the motion mask.
        factor: ``image_downsample``.

    Returns:
        The smaller mask (``mask`` itself when f is 1).
    """
    return _reduce(mask, factor, _any)


def transport_warning(width: int, height: int, factor: int,
                      env: Mapping[str, str] | None = None) -> str | None:
    """One line when ``~/flow`` at this size will likely be fragmented by the DDS transport.

    Fast DDS (the default RMW) without a profile file (``FASTDDS_DEFAULT_PROFILES_FILE`` /
    ``FASTRTPS_DEFAULT_PROFILES_FILE``) has a 512 KB shared-memory segment; Cyclone DDS
    without ``CYCLONEDDS_URI`` sends 64 KB UDP datagrams. Other RMW implementations are not
    judged (None).

    Args:
        width: sensor width.
        height: sensor height.
        factor: ``image_downsample``.
        env: the environment (default ``os.environ``).

    Returns:
        The warning, or None when the flow image fits or the transport is configured.
    """
    env = os.environ if env is None else env
    rmw = env.get("RMW_IMPLEMENTATION", "") or "rmw_fastrtps_cpp"
    if rmw.startswith("rmw_fastrtps"):
        if env.get("FASTDDS_DEFAULT_PROFILES_FILE") or env.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
            return None
        limit, what = FASTDDS_DEFAULT_SEGMENT, "Fast DDS's default 512 KB shared-memory segment"
        fix = ("export FASTDDS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix teto_ros)/share/teto_ros/"
               "config/fastdds_shm.xml (for the driver too)")
    elif rmw == "rmw_cyclonedds_cpp":
        if env.get("CYCLONEDDS_URI"):
            return None
        limit, what = UDP_DATAGRAM, "Cyclone DDS's untuned UDP (64 KB datagrams)"
        fix = "set CYCLONEDDS_URI with a large SocketReceiveBufferSize (docs/nodes.md)"
    else:
        return None
    w, h = downsampled_size(width, height, factor)
    size = flow_bytes(width, height, factor)
    if size <= limit:
        return None
    fits = [f for f in DOWNSAMPLE_FACTORS if f > factor and flow_bytes(width, height, f) <= limit]
    ds = f"image_downsample:={fits[0]}" if fits else "a larger image_downsample"
    return (f"~/flow at {w}x{h} is {size / 1e6:.1f} MB per output, more than {what} "
            f"(no DDS profile set): images will be fragmented, best-effort subscribers such as "
            f"`ros2 topic hz` see few of them and event packets can be lost. Use the project's "
            f"DDS profile ({fix}), {ds}, or a compressed image transport")
