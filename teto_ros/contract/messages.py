"""Message conversions for the tracker's outputs, usable with and without rclpy.

Everything here is a pure function over numpy arrays; messages are built through a
*factory* so that the same code makes rclpy messages (the live node) and rosbags
dataclasses (``teto track``, the demo recorder):

    factory(typename, **fields) -> message      # missing fields take their defaults
    factory.u8(buffer) -> value for a uint8[] field (array.array('B') / numpy uint8)

    factory.cdr_equals(raw, msg, typename) -> whether CDR bytes ``raw`` are ``msg``

:class:`RosbagsFactory` needs only rosbags; the live nodes' factory,
:class:`teto_ros.nodes.rclpy_factory.RclpyFactory`, lives with the nodes (this package never
imports rclpy, so the ROS-free tests and ``teto track`` use it).

Layouts (documented in docs/nodes.md):

* ``~/flow``: sensor_msgs/Image ``32FC2``, row-major, channel 0 = dx, channel 1 = dy,
  little endian, ``step = 8 * width``; pixels per output interval.
* ``~/motion_mask``: ``mono8``, 0 or 255.
* ``~/flow_viz``, ``~/event_frame``, ``~/tracks_viz``: ``rgb8``.
* ``~/tracks``: sensor_msgs/PointCloud2, ``height = 1``, ``width = number of tracks``,
  ``point_step = 24``, fields (name, offset, datatype): id (0, UINT32), x (4, FLOAT32),
  y (8, FLOAT32), visible (12, UINT8), confidence (16, FLOAT32), age (20, UINT32; number of
  outputs since the track was seeded). x, y are pixel coordinates (column, row; pixel
  centres at integers).
"""

from __future__ import annotations

import functools
from typing import Any, Mapping, Sequence

import numpy as np

from teto_ros.contract.cdr import CdrWriter
from teto_ros.contract.errors import ConversionError
from teto_ros.contract.stamps import NS_PER_S, split_ns

# --------------------------------------------------------------------------- images

# sensor_msgs/Image encoding -> (numpy dtype, channels)
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "mono16": ("<u2", 1),
    "16UC1": ("<u2", 1),
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "8UC3": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "8UC4": ("u1", 4),
    "32FC1": ("<f4", 1),
    "32FC2": ("<f4", 2),
    "32FC3": ("<f4", 3),
    "64FC1": ("<f8", 1),
}


def image_fields(array_hw: np.ndarray, encoding: str) -> dict[str, Any]:
    """Field values of a sensor_msgs/Image holding ``array_hw`` in ``encoding``.

    Args:
        array_hw: (H, W) or (H, W, C) array; converted to the encoding's dtype.
        encoding: a key of :data:`IMAGE_ENCODINGS` ("rgb8", "mono8", "32FC2", ...).

    Returns:
        dict(height, width, encoding, is_bigendian, step, data) with ``data`` a contiguous
        little-endian ``bytes``-compatible numpy uint8 view.

    Raises:
        ConversionError: an unknown encoding, or a shape with the wrong channel count.
    """
    if encoding not in IMAGE_ENCODINGS:
        raise ConversionError(f"image encoding {encoding!r} is not supported (known: "
                              f"{sorted(IMAGE_ENCODINGS)})")
    dt, ch = IMAGE_ENCODINGS[encoding]
    a = np.asarray(array_hw)
    if a.ndim == 2 and ch == 1:
        pass
    elif a.ndim == 3 and a.shape[2] == ch:
        pass
    else:
        raise ConversionError(f"array of shape {a.shape} does not match encoding {encoding!r} "
                              f"({ch} channel(s))")
    a = np.ascontiguousarray(a, dtype=np.dtype(dt))
    h, w = a.shape[:2]
    return {
        "height": int(h),
        "width": int(w),
        "encoding": encoding,
        "is_bigendian": False,
        "step": int(w * ch * a.dtype.itemsize),
        "data": a.reshape(-1).view(np.uint8),
    }


def image_to_array(msg: Any) -> np.ndarray:
    """The pixels of a sensor_msgs/Image-like object, in its own encoding (no colour change).

    Honours ``step`` padding and ``is_bigendian``.

    Args:
        msg: anything with height, width, step, encoding, is_bigendian and data.

    Returns:
        (H, W) or (H, W, C) array in native byte order.

    Raises:
        ConversionError: an unknown encoding, zero size, a step below the row size or short
            data (the message names which).
    """
    enc = str(msg.encoding)
    if enc not in IMAGE_ENCODINGS:
        raise ConversionError(f"image encoding {enc!r} is not supported (known: "
                              f"{sorted(IMAGE_ENCODINGS)})")
    dt, ch = IMAGE_ENCODINGS[enc]
    dtype = np.dtype(dt)
    if msg.is_bigendian and dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * ch * dtype.itemsize
    if h == 0 or w == 0:
        raise ConversionError(f"image has zero size ({w}x{h})")
    if step < row:
        raise ConversionError(f"image step {step} is smaller than width*channels*size = {row} "
                              f"({enc}, {w}x{h})")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < step * (h - 1) + row:
        raise ConversionError(f"image data has {buf.size} bytes, {enc} {w}x{h} step {step} needs "
                              f"{step * h}")
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
    out = np.ascontiguousarray(rows).view(dtype).reshape((h, w, ch) if ch > 1 else (h, w))
    return out.astype(dtype.newbyteorder("="), copy=False)


def image_to_rgb(msg: Any) -> np.ndarray:
    """A camera image as RGB, for overlays.

    Mono images become grey (16-bit: the high byte; float: scaled from min..max).

    Args:
        msg: a sensor_msgs/Image-like object.

    Returns:
        (H, W, 3) uint8 RGB.

    Raises:
        ConversionError: an encoding :func:`image_to_array` cannot read or that has no RGB
            view.
    """
    a = image_to_array(msg)
    enc = str(msg.encoding)
    if enc in ("rgb8", "8UC3"):
        return a
    if enc == "bgr8":
        return a[..., ::-1].copy()
    if enc in ("rgba8", "8UC4"):
        return a[..., :3].copy()
    if enc == "bgra8":
        return a[..., 2::-1].copy()
    if a.ndim == 2:
        if a.dtype == np.uint16:
            a = (a >> 8).astype(np.uint8)
        elif a.dtype != np.uint8:
            lo, hi = float(np.nanmin(a)), float(np.nanmax(a))
            a = ((a - lo) / max(hi - lo, 1e-9) * 255).astype(np.uint8)
        return np.repeat(a[..., None], 3, axis=2)
    raise ConversionError(f"cannot show image encoding {enc!r} as RGB")


def flow_fields(flow: np.ndarray) -> dict[str, Any]:
    """Image fields of a flow field in ``32FC2``.

    Args:
        flow: (H, W, 2) flow (dx, dy) in pixels.

    Returns:
        The :func:`image_fields` dict.

    Raises:
        ConversionError: not (H, W, 2).
    """
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ConversionError(f"flow must be (H, W, 2), got shape {flow.shape}")
    return image_fields(flow.astype(np.float32, copy=False), "32FC2")


def mask_fields(mask: np.ndarray) -> dict[str, Any]:
    """Image fields of a mask in ``mono8`` (0 / 255).

    Args:
        mask: (H, W) array, true where set.

    Returns:
        The :func:`image_fields` dict.

    Raises:
        ConversionError: not (H, W).
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ConversionError(f"mask must be (H, W), got shape {mask.shape}")
    return image_fields(np.where(mask.astype(bool), np.uint8(255), np.uint8(0)), "mono8")


# --------------------------------------------------------------------------- tracks (PointCloud2)

POINTFIELD_INT8, POINTFIELD_UINT8, POINTFIELD_INT16, POINTFIELD_UINT16 = 1, 2, 3, 4
POINTFIELD_INT32, POINTFIELD_UINT32, POINTFIELD_FLOAT32, POINTFIELD_FLOAT64 = 5, 6, 7, 8
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}
# (numpy kind, itemsize) -> PointField datatype
POINTFIELD_OF_DTYPE = {(np.dtype(d).kind, np.dtype(d).itemsize): k
                       for k, d in _POINTFIELD_DTYPES.items()}

# (name, offset, datatype) in the order published
TRACK_FIELDS: tuple[tuple[str, int, int], ...] = (
    ("id", 0, POINTFIELD_UINT32),
    ("x", 4, POINTFIELD_FLOAT32),
    ("y", 8, POINTFIELD_FLOAT32),
    ("visible", 12, POINTFIELD_UINT8),
    ("confidence", 16, POINTFIELD_FLOAT32),
    ("age", 20, POINTFIELD_UINT32),
)
TRACK_POINT_STEP = 24
TRACK_DTYPE = np.dtype(
    {
        "names": [f[0] for f in TRACK_FIELDS],
        "formats": [_POINTFIELD_DTYPES[f[2]] for f in TRACK_FIELDS],
        "offsets": [f[1] for f in TRACK_FIELDS],
        "itemsize": TRACK_POINT_STEP,
    }
)


def tracks_to_records(tracks: Any) -> np.ndarray:
    """The PointCloud2 records of a set of tracks.

    Args:
        tracks: a TrackSet-like object (ids, xy and optionally visible, confidence, age;
            missing ones default to 1, 1.0, 0).

    Returns:
        (N,) :data:`TRACK_DTYPE` records.
    """
    ids = np.asarray(tracks.ids).reshape(-1)
    n = ids.shape[0]
    xy = (np.asarray(tracks.xy, dtype=np.float32).reshape(n, 2) if n
          else np.zeros((0, 2), np.float32))
    rec = np.zeros(n, dtype=TRACK_DTYPE)
    rec["id"] = ids
    rec["x"] = xy[:, 0]
    rec["y"] = xy[:, 1]
    for name, default in (("visible", 1), ("confidence", 1.0), ("age", 0)):
        val = getattr(tracks, name, None)
        rec[name] = default if val is None else np.asarray(val).reshape(-1)
    return rec


def cloud_fields(records: np.ndarray) -> dict[str, Any]:
    """PointCloud2 field values of track records.

    Args:
        records: (N,) :data:`TRACK_DTYPE` records.

    Returns:
        dict(height, width, fields, is_bigendian, point_step, row_step, data, is_dense),
        ``fields`` as (name, offset, datatype, count) tuples and ``data`` a uint8 view.
    """
    records = np.ascontiguousarray(records, dtype=TRACK_DTYPE)
    n = int(records.shape[0])
    return {
        "height": 1,
        "width": n,
        "fields": [(name, off, dt, 1) for name, off, dt in TRACK_FIELDS],
        "is_bigendian": False,
        "point_step": TRACK_POINT_STEP,
        "row_step": TRACK_POINT_STEP * n,
        "data": records.view(np.uint8).reshape(-1),
        "is_dense": True,
    }


def cloud_to_records(msg: Any, required: Sequence[str] = ("id", "x", "y")) -> np.ndarray:
    """The points of any PointCloud2-like object as a structured array (fields by name).

    Works for arbitrary field order / offsets / point_step (not only ours).

    Args:
        msg: anything with fields, point_step, width, height, is_bigendian and data.
        required: field names that must be present.

    Returns:
        (width * height,) structured array with one field per PointField.

    Raises:
        ConversionError: an unknown datatype, a missing required field or short data.
    """
    fields = list(msg.fields)
    names, formats, offsets = [], [], []
    for f in fields:
        if int(f.datatype) not in _POINTFIELD_DTYPES:
            raise ConversionError(
                f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        dt = np.dtype(_POINTFIELD_DTYPES[int(f.datatype)])
        if msg.is_bigendian:
            dt = dt.newbyteorder(">")
        count = max(int(getattr(f, "count", 1) or 1), 1)
        names.append(str(f.name))
        formats.append(dt if count == 1 else (dt, (count,)))
        offsets.append(int(f.offset))
    for r in required:
        if r not in names:
            raise ConversionError(f"PointCloud2 has no field {r!r} (fields: {names})")
    step = int(msg.point_step)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    n = int(msg.width) * int(msg.height)
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < n * step:
        raise ConversionError(f"PointCloud2 data has {buf.size} bytes, {n} points x {step} need "
                              f"{n * step}")
    return np.frombuffer(buf[: n * step].tobytes(), dtype=dtype, count=n)


# --------------------------------------------------------------------------- markers


def track_colors(ids: np.ndarray) -> np.ndarray:
    """Stable pseudo-random colours of track ids (golden-ratio hues).

    Args:
        ids: (N,) track ids.

    Returns:
        (N, 3) float RGB in [0.2, 1].
    """
    ids = np.asarray(ids, dtype=np.uint64)
    hue = (ids.astype(np.float64) * 0.6180339887498949) % 1.0
    h6 = hue * 6.0
    i = np.floor(h6).astype(int) % 6
    f = h6 - np.floor(h6)
    v, s = 1.0, 0.8
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack([np.full_like(f, v), t, np.full_like(f, p)], -1),
            np.stack([q, np.full_like(f, v), np.full_like(f, p)], -1),
            np.stack([np.full_like(f, p), np.full_like(f, v), t], -1),
            np.stack([np.full_like(f, p), q, np.full_like(f, v)], -1),
            np.stack([t, np.full_like(f, p), np.full_like(f, v)], -1),
            np.stack([np.full_like(f, v), np.full_like(f, p), q], -1),
        ],
        0,
    )
    return table[i, np.arange(len(ids))] if len(ids) else np.zeros((0, 3))


# --------------------------------------------------------------------------- factories


def _split_type(typename: str) -> tuple[str, str]:
    parts = typename.split("/")
    if len(parts) == 3:
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ConversionError(f"bad message type name {typename!r} (want pkg/msg/Name)")


def _full_type(typename: str) -> str:
    pkg, name = _split_type(typename)
    return f"{pkg}/msg/{name}"


class RosbagsFactory:
    """Builds rosbags dataclass messages; unspecified fields get type defaults.

    ``factory("pkg/msg/Name", **fields)`` gives a message; the builders of this module take
    such a factory (or the rclpy one, :class:`teto_ros.nodes.rclpy_factory.RclpyFactory`).

    Args:
        typestore: the rosbags typestore (None: :func:`teto_ros.io.typestore.get_typestore`,
            falling back to rosbags' ROS 2 Humble store).
    """

    _BASE_NUMPY = {
        "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
        "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
        "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64,
    }

    def __init__(self, typestore: Any = None):
        if typestore is None:
            try:
                from teto_ros.io.typestore import get_typestore

                typestore = get_typestore()
            except Exception:  # the bag module is optional for pure conversions
                from rosbags.typesys import Stores
                from rosbags.typesys import get_typestore as _gt

                typestore = _gt(Stores.ROS2_HUMBLE)
        self.typestore = typestore

    def u8(self, buf: Any) -> np.ndarray:
        """A ``uint8[]`` field value.

        Args:
            buf: bytes-like or numpy array.

        Returns:
            A flat uint8 numpy view (no copy).
        """
        return (np.frombuffer(buf, dtype=np.uint8) if not isinstance(buf, np.ndarray)
                else buf.view(np.uint8).reshape(-1))

    def _default(self, node: tuple) -> Any:
        from rosbags.interfaces import Nodetype

        kind, detail = node
        if kind == Nodetype.BASE:
            base = detail[0]
            if base == "string" or base == "wstring":
                return ""
            if base == "bool":
                return False
            if base.startswith("float"):
                return 0.0
            return 0
        if kind == Nodetype.NAME:
            return self(detail)
        if kind == Nodetype.ARRAY:
            sub, length = detail
            if sub[0] == Nodetype.BASE and sub[1][0] in self._BASE_NUMPY:
                return np.zeros(length, dtype=self._BASE_NUMPY[sub[1][0]])
            return [self._default(sub) for _ in range(length)]
        if kind == Nodetype.SEQUENCE:
            sub, _ = detail
            if sub[0] == Nodetype.BASE and sub[1][0] in self._BASE_NUMPY:
                return np.zeros(0, dtype=self._BASE_NUMPY[sub[1][0]])
            return []
        raise ConversionError(f"unknown field node {node!r}")

    def __call__(self, typename: str, **fields: Any) -> Any:
        """A message of the typestore; fields not given take their type's default.

        Args:
            typename: e.g. ``"sensor_msgs/msg/Image"`` (``/msg/`` may be left out).
            **fields: field values by name.

        Returns:
            The rosbags message object.

        Raises:
            ConversionError: a type not in the typestore or a field it does not have.
        """
        full = _full_type(typename)
        if full not in self.typestore.types:
            raise ConversionError(f"message type {full} is not in the typestore")
        cls = self.typestore.types[full]
        _, fdefs = self.typestore.fielddefs[full]
        kwargs = {}
        for name, node in fdefs:
            if name in fields:
                kwargs[name] = fields.pop(name)
            else:
                kwargs[name] = self._default(node)
        if fields:
            raise ConversionError(f"{full} has no field(s) {sorted(fields)}")
        return cls(**kwargs)

    def points(self, xyz: np.ndarray) -> list:
        """geometry_msgs/Point messages (fast path, no per-field defaults).

        Args:
            xyz: (N, 3) coordinates.

        Returns:
            A list of N Point messages.
        """
        cls = self.typestore.types["geometry_msgs/msg/Point"]
        return [cls(x, y, z) for x, y, z in np.asarray(xyz, np.float64).tolist()]

    def colors(self, rgba: np.ndarray) -> list:
        """std_msgs/ColorRGBA messages.

        Args:
            rgba: (N, 4) colours in [0, 1].

        Returns:
            A list of N ColorRGBA messages.
        """
        cls = self.typestore.types["std_msgs/msg/ColorRGBA"]
        return [cls(r, g, b, a) for r, g, b, a in np.asarray(rgba, np.float64).tolist()]

    def serialize(self, msg: Any, typename: str) -> bytes:
        """CDR bytes of a message.

        Args:
            msg: a message of this factory.
            typename: its type ("pkg/msg/Name" or "pkg/Name").

        Returns:
            The serialised message (XCDR1 little endian).
        """
        return bytes(self.typestore.serialize_cdr(msg, _full_type(typename)))

    def cdr_equals(self, raw: bytes, msg: Any, typename: str) -> bool:
        """Whether ``raw`` is the typestore's serialisation of ``msg`` (padding zeroed alike).

        Args:
            raw: CDR bytes.
            msg: a message of this factory.
            typename: its type.

        Returns:
            True when the bytes are equal.
        """
        return self.serialize(msg, typename) == bytes(raw)


# --------------------------------------------------------------------------- builders


def make_time(factory: Any, t_ns: int) -> Any:
    """A builtin_interfaces/Time.

    Args:
        factory: a message factory (:class:`RosbagsFactory` or the rclpy one).
        t_ns: the time in ns.

    Returns:
        The message.
    """
    sec, nsec = split_ns(t_ns)
    return factory("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)


def make_header(factory: Any, t_ns: int, frame_id: str) -> Any:
    """A std_msgs/Header.

    Args:
        factory: a message factory.
        t_ns: the stamp in ns.
        frame_id: the frame id.

    Returns:
        The message.
    """
    return factory("std_msgs/msg/Header", stamp=make_time(factory, t_ns), frame_id=str(frame_id))


def make_image(factory: Any, fields: Mapping[str, Any], t_ns: int, frame_id: str) -> Any:
    """A sensor_msgs/Image from :func:`image_fields` values.

    Args:
        factory: a message factory.
        fields: height, width, encoding, is_bigendian, step and data.
        t_ns: the stamp in ns.
        frame_id: the frame id.

    Returns:
        The message.
    """
    f = dict(fields)
    f["data"] = factory.u8(f["data"])
    return factory("sensor_msgs/msg/Image", header=make_header(factory, t_ns, frame_id), **f)


def make_track_cloud(factory: Any, tracks: Any, t_ns: int, frame_id: str) -> Any:
    """The sensor_msgs/PointCloud2 of a set of tracks (``~/tracks``, :data:`TRACK_FIELDS`).

    Args:
        factory: a message factory.
        tracks: a TrackSet-like object (:func:`tracks_to_records`).
        t_ns: the stamp in ns.
        frame_id: the frame id.

    Returns:
        The message.
    """
    f = cloud_fields(tracks_to_records(tracks))
    pfs = [
        factory("sensor_msgs/msg/PointField", name=n, offset=int(o), datatype=int(d), count=int(c))
        for n, o, d, c in f.pop("fields")
    ]
    f["data"] = factory.u8(f["data"])
    return factory("sensor_msgs/msg/PointCloud2", header=make_header(factory, t_ns, frame_id),
                   fields=pfs, **f)


def _marker_geometry(tracks: Any, history: Mapping[int, np.ndarray] | None, scale: float):
    """What the markers of :func:`make_track_markers` hold: (points (N, 3) float64 metres,
    colours (N, 4) float32) of the visible tracks and, with ``history``, of the trail segments
    (``None`` without history)."""
    rec = tracks_to_records(tracks)

    def xyz(xy):
        xy = np.asarray(xy, np.float64).reshape(-1, 2) * scale
        return np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1)

    vis = rec[rec["visible"] > 0]
    cols = track_colors(vis["id"])
    rgba = (np.concatenate([cols, np.ones((len(cols), 1))], axis=1) if len(cols)
            else np.zeros((0, 4)))
    dots = (xyz(np.stack([vis["x"], vis["y"]], axis=1)), rgba.astype(np.float32))
    if not history:
        return dots, None
    segs, seg_cols = [], []
    for tid, c in zip(vis["id"].tolist(), rgba):
        h = history.get(int(tid))
        if h is None or len(h) < 2:
            continue
        h = np.asarray(h, dtype=np.float64)
        # LINE_LIST: consecutive pairs of points are segments
        segs.append(np.stack([h[:-1], h[1:]], axis=1).reshape(-1, 2))
        seg_cols.append(np.repeat(c[None, :], 2 * (len(h) - 1), axis=0))
    pts = np.concatenate(segs) if segs else np.zeros((0, 2))
    pcols = np.concatenate(seg_cols) if seg_cols else np.zeros((0, 4))
    pcols[:, 3] = 0.8
    return dots, (xyz(pts), pcols.astype(np.float32))


def make_track_markers(factory: Any, tracks: Any, t_ns: int, frame_id: str,
                       history: Mapping[int, np.ndarray] | None = None, scale: float = 0.001,
                       point_size: float = 4.0, lifetime_s: float = 0.5) -> Any:
    """The visualization_msgs/MarkerArray of a set of tracks (``~/tracks_markers``).

    A DELETEALL, one POINTS marker (visible tracks, coloured by id) and one LINE_LIST marker
    with the recent trail of each track when ``history`` is given. Pixel coordinates are
    scaled by ``scale`` (metres per pixel), x right, y down, z = 0, in ``frame_id``.
    :func:`track_markers_cdr` builds the same message as CDR bytes.

    Args:
        factory: a message factory.
        tracks: a TrackSet-like object.
        t_ns: the stamp in ns.
        frame_id: the frame id.
        history: ``{id: (K, 2) xy}`` recent positions per track (None: no trails).
        scale: metres per pixel.
        point_size: dot size in pixels.
        lifetime_s: marker lifetime (s).

    Returns:
        The message.
    """
    (dots, dot_cols), trail = _marker_geometry(tracks, history, scale)
    header = make_header(factory, t_ns, frame_id)
    lsec, lnsec = split_ns(int(lifetime_s * NS_PER_S))
    lifetime = factory("builtin_interfaces/msg/Duration", sec=lsec, nanosec=lnsec)
    identity = factory(
        "geometry_msgs/msg/Pose",
        position=factory("geometry_msgs/msg/Point", x=0.0, y=0.0, z=0.0),
        orientation=factory("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
    )
    white = factory("std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=1.0)

    def marker(mid, mtype, width, height, pts, cols):
        return factory(
            "visualization_msgs/msg/Marker",
            header=header, ns="tracks", id=mid, type=mtype, action=0, pose=identity,
            scale=factory("geometry_msgs/msg/Vector3", x=width, y=height, z=0.0),
            color=white, lifetime=lifetime, points=factory.points(pts),
            colors=factory.colors(cols),
        )

    # identity pose on the DELETEALL too: rclpy's default quaternion is w = 1, rosbags' w = 0
    markers = [factory("visualization_msgs/msg/Marker", header=header, ns="tracks", id=0,
                       action=3, pose=identity)]
    markers.append(marker(1, 8, point_size * scale, point_size * scale, dots, dot_cols))
    if trail is not None:
        markers.append(marker(2, 5, point_size * scale * 0.4, 0.0, *trail))
    return factory("visualization_msgs/msg/MarkerArray", markers=markers)


def track_markers_cdr(
    tracks: Any,
    t_ns: int,
    frame_id: str,
    history: Mapping[int, np.ndarray] | None = None,
    scale: float = 0.001,
    point_size: float = 4.0,
    lifetime_s: float = 0.5,
) -> bytes:
    """:func:`make_track_markers` serialised as XCDR1 little endian, without message objects.

    The visualization_msgs/Marker layout of ROS 2 Humble and later (texture, uv_coordinates
    and mesh_file included); an order of magnitude cheaper than building and serialising
    message objects (docs/benchmarks.md, design measurements). ``tracker_node`` checks it
    against the installed message type at start and uses message objects if they differ.

    Args:
        tracks: a TrackSet-like object.
        t_ns: the stamp in ns.
        frame_id: the frame id.
        history: ``{id: (K, 2) xy}`` recent positions per track (None: no trails).
        scale: metres per pixel.
        point_size: dot size in pixels.
        lifetime_s: marker lifetime (s).

    Returns:
        The serialised MarkerArray.
    """
    (dots, dot_cols), trail = _marker_geometry(tracks, history, scale)
    sec, nsec = split_ns(t_ns)
    lsec, lnsec = split_ns(int(lifetime_s * NS_PER_S))
    w = CdrWriter()
    w.u32(2 if trail is None else 3)

    def marker(mid, mtype, action, pose, scl, color, life, pts, cols):
        w.header(sec, nsec, frame_id)
        w.string("tracks")
        w.values("i", (mid, mtype, action))
        w.values("d", pose)
        w.values("d", scl)
        w.values("f", color)
        w.values("i", life)
        w.u8(0)  # frame_locked
        w.seq(pts, 8)
        w.seq(cols, 4)
        w.string("")  # texture_resource
        w.header(0, 0, "")  # texture: sensor_msgs/CompressedImage
        w.string("")
        w.u32(0)
        w.u32(0)  # uv_coordinates
        w.string("")  # text
        w.string("")  # mesh_resource
        w.string("")  # mesh_file.filename
        w.u32(0)  # mesh_file.data
        w.u8(0)  # mesh_use_embedded_materials

    none3, none4 = np.zeros((0, 3)), np.zeros((0, 4), np.float32)
    identity = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    # DELETEALL
    marker(0, 0, 3, identity, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0, 0), none3, none4)
    ps = point_size * scale
    marker(1, 8, 0, identity, (ps, ps, 0.0), (1.0, 1.0, 1.0, 1.0), (lsec, lnsec), dots, dot_cols)
    if trail is not None:
        marker(2, 5, 0, identity, (ps * 0.4, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0), (lsec, lnsec),
               *trail)
    return w.bytes()


def track_markers_cdr_matches(factory: Any) -> bool:
    """Whether :func:`track_markers_cdr` gives the MarkerArray of ``factory``'s message types.

    For a :class:`RosbagsFactory`: the bytes its typestore serialises (padding zeroed alike);
    for rclpy: the message read back equal to :func:`make_track_markers` (trails included);
    each factory's ``cdr_equals`` says which.

    Args:
        factory: a message factory with ``cdr_equals``.

    Returns:
        True when they agree; False on any difference or error (the caller then uses message
        objects).
    """
    try:
        class _T:
            ids = np.array([3, 9], np.uint32)
            xy = np.array([[1.0, 2.0], [3.5, 4.5]], np.float32)
            visible = np.array([True, True])
            confidence = np.array([1.0, 0.5], np.float32)
            age = np.array([1, 2], np.uint32)

        hist = {3: np.array([[0.0, 0.0], [1.0, 2.0]])}
        ref = make_track_markers(factory, _T, 1_000_000_007, "f", history=hist)
        raw = track_markers_cdr(_T, 1_000_000_007, "f", history=hist)
        return bool(factory.cdr_equals(raw, ref, "visualization_msgs/msg/MarkerArray"))
    except Exception:
        return False


def track_markers_builder(factory: Any) -> tuple[Any, bool]:
    """The marker builder to use with ``factory``'s message types.

    Args:
        factory: a message factory.

    Returns:
        ``(build, as_cdr)``: ``build(tracks, t_ns, frame_id, history=..., scale=...)`` gives
        the MarkerArray as CDR bytes (``as_cdr`` True) where :func:`track_markers_cdr_matches`
        ``factory``'s types, else as message objects of ``factory``.
    """
    if track_markers_cdr_matches(factory):
        return track_markers_cdr, True
    return functools.partial(make_track_markers, factory), False
