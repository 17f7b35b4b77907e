"""Message conversions for the tracker's outputs, usable with and without rclpy.

Everything here is a pure function over numpy arrays; messages are built through a
*factory* so that the same code makes rclpy messages (the live node) and rosbags
dataclasses (``teto track``, the demo recorder):

    factory(typename, **fields) -> message      # missing fields take their defaults
    factory.u8(buffer) -> value for a uint8[] field (array.array('B') / numpy uint8)

:class:`RosbagsFactory` needs only rosbags; :class:`RclpyFactory` imports the rclpy
message packages lazily (this module itself never imports rclpy at import time, so the
ROS-free tests and ``teto track`` can use it).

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

import array
import functools
import importlib
import struct
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from teto_ros.io.msgs import IMAGE_ENCODINGS  # encoding -> (numpy dtype, channels), shared with io


class ConversionError(ValueError):
    """A message could not be converted (wrong encoding, size, missing field ...)."""


# --------------------------------------------------------------------------- time stamps

NS_PER_S = 1_000_000_000


def split_ns(t_ns: int) -> tuple[int, int]:
    """ns since epoch -> (sec, nanosec) as builtin_interfaces/Time wants (nanosec in [0, 1e9))."""
    t_ns = int(t_ns)
    sec, nsec = divmod(t_ns, NS_PER_S)
    if not (-(2**31) <= sec < 2**31):
        raise ConversionError(f"time stamp {t_ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return int(sec), int(nsec)


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time-like object (``sec``, ``nanosec``) -> int ns."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


# --------------------------------------------------------------------------- images



def image_fields(array_hw: np.ndarray, encoding: str) -> dict[str, Any]:
    """Field values of a sensor_msgs/Image holding ``array_hw`` (H, W[, C]) in ``encoding``.

    Returns dict(height, width, encoding, is_bigendian, step, data) with ``data`` a
    contiguous little-endian ``bytes``-compatible numpy uint8 view.
    """
    if encoding not in IMAGE_ENCODINGS:
        raise ConversionError(f"image encoding {encoding!r} is not supported (known: {sorted(IMAGE_ENCODINGS)})")
    dt, ch = IMAGE_ENCODINGS[encoding]
    a = np.asarray(array_hw)
    if a.ndim == 2 and ch == 1:
        pass
    elif a.ndim == 3 and a.shape[2] == ch:
        pass
    else:
        raise ConversionError(f"array of shape {a.shape} does not match encoding {encoding!r} ({ch} channel(s))")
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
    """A sensor_msgs/Image-like object -> numpy (H, W[, C]) in its own encoding (no colour change).

    Honours ``step`` padding and ``is_bigendian``; raises :class:`ConversionError` naming the
    problem for unknown encodings or short data.
    """
    enc = str(msg.encoding)
    if enc not in IMAGE_ENCODINGS:
        raise ConversionError(f"image encoding {enc!r} is not supported (known: {sorted(IMAGE_ENCODINGS)})")
    dt, ch = IMAGE_ENCODINGS[enc]
    dtype = np.dtype(dt)
    if msg.is_bigendian and dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * ch * dtype.itemsize
    if h == 0 or w == 0:
        raise ConversionError(f"image has zero size ({w}x{h})")
    if step < row:
        raise ConversionError(f"image step {step} is smaller than width*channels*size = {row} ({enc}, {w}x{h})")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < step * (h - 1) + row:
        raise ConversionError(f"image data has {buf.size} bytes, {enc} {w}x{h} step {step} needs {step * h}")
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
    out = np.ascontiguousarray(rows).view(dtype).reshape((h, w, ch) if ch > 1 else (h, w))
    return out.astype(dtype.newbyteorder("="), copy=False)


def image_to_rgb(msg: Any) -> np.ndarray:
    """A camera image -> (H, W, 3) uint8 RGB (for overlays)."""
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
    """(H, W, 2) float flow -> Image fields in ``32FC2``."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ConversionError(f"flow must be (H, W, 2), got shape {flow.shape}")
    return image_fields(flow.astype(np.float32, copy=False), "32FC2")


def mask_fields(mask: np.ndarray) -> dict[str, Any]:
    """(H, W) bool mask -> Image fields in ``mono8`` with 0 / 255."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ConversionError(f"mask must be (H, W), got shape {mask.shape}")
    return image_fields(np.where(mask.astype(bool), np.uint8(255), np.uint8(0)), "mono8")


# --------------------------------------------------------------------------- tracks (PointCloud2)

POINTFIELD_INT8, POINTFIELD_UINT8, POINTFIELD_INT16, POINTFIELD_UINT16 = 1, 2, 3, 4
POINTFIELD_INT32, POINTFIELD_UINT32, POINTFIELD_FLOAT32, POINTFIELD_FLOAT64 = 5, 6, 7, 8
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}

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
    """A TrackSet-like object (ids, xy, visible, confidence, age) -> TRACK_DTYPE records."""
    ids = np.asarray(tracks.ids).reshape(-1)
    n = ids.shape[0]
    xy = np.asarray(tracks.xy, dtype=np.float32).reshape(n, 2) if n else np.zeros((0, 2), np.float32)
    rec = np.zeros(n, dtype=TRACK_DTYPE)
    rec["id"] = ids
    rec["x"] = xy[:, 0]
    rec["y"] = xy[:, 1]
    for name, default in (("visible", 1), ("confidence", 1.0), ("age", 0)):
        val = getattr(tracks, name, None)
        rec[name] = default if val is None else np.asarray(val).reshape(-1)
    return rec


def cloud_fields(records: np.ndarray) -> dict[str, Any]:
    """TRACK_DTYPE records -> PointCloud2 field values (``fields`` as (name, offset, datatype, count))."""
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
    """Any PointCloud2-like object -> structured numpy array with its fields (by name).

    Works for arbitrary field order / offsets / point_step (not only ours). Raises
    :class:`ConversionError` if a required field is missing or the data is short.
    """
    fields = list(msg.fields)
    names, formats, offsets = [], [], []
    for f in fields:
        if int(f.datatype) not in _POINTFIELD_DTYPES:
            raise ConversionError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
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
        raise ConversionError(f"PointCloud2 data has {buf.size} bytes, {n} points x {step} need {n * step}")
    return np.frombuffer(buf[: n * step].tobytes(), dtype=dtype, count=n)


# --------------------------------------------------------------------------- markers


def track_colors(ids: np.ndarray) -> np.ndarray:
    """Stable pseudo-random (N, 3) float colours in [0.2, 1] from track ids (golden-ratio hues)."""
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
    """Builds rosbags dataclass messages; unspecified fields get type defaults."""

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
                from rosbags.typesys import Stores, get_typestore as _gt

                typestore = _gt(Stores.ROS2_HUMBLE)
        self.typestore = typestore

    def u8(self, buf: Any) -> np.ndarray:
        return np.frombuffer(buf, dtype=np.uint8) if not isinstance(buf, np.ndarray) else buf.view(np.uint8).reshape(-1)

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
        """geometry_msgs/Point list from an (N, 3) array (fast path, no per-field defaults)."""
        cls = self.typestore.types["geometry_msgs/msg/Point"]
        return [cls(x, y, z) for x, y, z in np.asarray(xyz, np.float64).tolist()]

    def colors(self, rgba: np.ndarray) -> list:
        cls = self.typestore.types["std_msgs/msg/ColorRGBA"]
        return [cls(r, g, b, a) for r, g, b, a in np.asarray(rgba, np.float64).tolist()]

    def serialize(self, msg: Any, typename: str) -> bytes:
        return bytes(self.typestore.serialize_cdr(msg, _full_type(typename)))


class RclpyFactory:
    """Builds rclpy messages from the installed Python message packages (imported lazily)."""

    byte_as_bytes = True  # rclpy represents the ROS ``byte`` type as a 1-byte bytes object

    def __init__(self) -> None:
        self._classes: dict[str, type] = {}

    def cls(self, typename: str) -> type:
        c = self._classes.get(typename)
        if c is None:
            pkg, name = _split_type(typename)
            try:
                c = getattr(importlib.import_module(f"{pkg}.msg"), name)
            except (ImportError, AttributeError) as exc:
                raise ConversionError(f"message type {typename} is not importable: {exc}") from exc
            self._classes[typename] = c
        return c

    def u8(self, buf: Any) -> array.array:
        out = array.array("B")
        out.frombytes(memoryview(np.ascontiguousarray(np.frombuffer(buf, dtype=np.uint8))))
        return out

    def __call__(self, typename: str, **fields: Any) -> Any:
        return self.cls(typename)(**fields)

    def points(self, xyz: np.ndarray) -> list:
        cls = self.cls("geometry_msgs/msg/Point")
        return [cls(x=x, y=y, z=z) for x, y, z in np.asarray(xyz, np.float64).tolist()]

    def colors(self, rgba: np.ndarray) -> list:
        cls = self.cls("std_msgs/msg/ColorRGBA")
        return [cls(r=r, g=g, b=b, a=a) for r, g, b, a in np.asarray(rgba, np.float32).tolist()]


# --------------------------------------------------------------------------- builders


def make_time(factory: Any, t_ns: int) -> Any:
    sec, nsec = split_ns(t_ns)
    return factory("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)


def make_header(factory: Any, t_ns: int, frame_id: str) -> Any:
    return factory("std_msgs/msg/Header", stamp=make_time(factory, t_ns), frame_id=str(frame_id))


def make_image(factory: Any, fields: Mapping[str, Any], t_ns: int, frame_id: str) -> Any:
    f = dict(fields)
    f["data"] = factory.u8(f["data"])
    return factory("sensor_msgs/msg/Image", header=make_header(factory, t_ns, frame_id), **f)


def make_flow_image(factory: Any, flow: np.ndarray, t_ns: int, frame_id: str) -> Any:
    return make_image(factory, flow_fields(flow), t_ns, frame_id)


def make_mask_image(factory: Any, mask: np.ndarray, t_ns: int, frame_id: str) -> Any:
    return make_image(factory, mask_fields(mask), t_ns, frame_id)


def make_rgb_image(factory: Any, rgb: np.ndarray, t_ns: int, frame_id: str) -> Any:
    return make_image(factory, image_fields(rgb, "rgb8"), t_ns, frame_id)


def make_track_cloud(factory: Any, tracks: Any, t_ns: int, frame_id: str) -> Any:
    f = cloud_fields(tracks_to_records(tracks))
    pfs = [
        factory("sensor_msgs/msg/PointField", name=n, offset=int(o), datatype=int(d), count=int(c))
        for n, o, d, c in f.pop("fields")
    ]
    f["data"] = factory.u8(f["data"])
    return factory("sensor_msgs/msg/PointCloud2", header=make_header(factory, t_ns, frame_id), fields=pfs, **f)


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
    rgba = np.concatenate([cols, np.ones((len(cols), 1))], axis=1) if len(cols) else np.zeros((0, 4))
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


def make_track_markers(
    factory: Any,
    tracks: Any,
    t_ns: int,
    frame_id: str,
    history: Mapping[int, np.ndarray] | None = None,
    scale: float = 0.001,
    point_size: float = 4.0,
    lifetime_s: float = 0.5,
) -> Any:
    """MarkerArray: a DELETEALL, one POINTS marker (visible tracks, coloured by id) and one
    LINE_LIST marker with the recent trail of each track when ``history`` is given
    (``{id: (K, 2) xy}``). Pixel coordinates are scaled by ``scale`` (metres per pixel),
    x right, y down, z = 0, in ``frame_id``. :func:`track_markers_cdr` builds the same
    message as CDR bytes."""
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
            color=white, lifetime=lifetime, points=factory.points(pts), colors=factory.colors(cols),
        )

    # identity pose on the DELETEALL too: rclpy's default quaternion is w = 1, rosbags' w = 0
    markers = [factory("visualization_msgs/msg/Marker", header=header, ns="tracks", id=0, action=3, pose=identity)]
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
    """:func:`make_track_markers` serialised as XCDR1 little endian, with the
    visualization_msgs/Marker layout of ROS 2 Humble and later (texture, uv_coordinates and
    mesh_file included), without message objects: ~2.5 ms instead of ~33 ms (build and
    serialise) for 256 tracks with 10-step trails. ``tracker_node`` checks it against the
    installed message type at start and uses message objects if they differ."""
    (dots, dot_cols), trail = _marker_geometry(tracks, history, scale)
    sec, nsec = split_ns(t_ns)
    lsec, lnsec = split_ns(int(lifetime_s * NS_PER_S))
    w = _CdrWriter()
    w.u32(2 if trail is None else 3)

    def marker(mid, mtype, action, pose, scl, color, life, pts, cols):
        w.header(sec, nsec, frame_id)
        w.string("tracks")
        w.i32s((mid, mtype, action))
        w.f64s(pose)
        w.f64s(scl)
        w.f32s(color)
        w.i32s(life)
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
    marker(0, 0, 3, identity, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0, 0), none3, none4)  # DELETEALL
    ps = point_size * scale
    marker(1, 8, 0, identity, (ps, ps, 0.0), (1.0, 1.0, 1.0, 1.0), (lsec, lnsec), dots, dot_cols)
    if trail is not None:
        marker(2, 5, 0, identity, (ps * 0.4, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0), (lsec, lnsec), *trail)
    return w.bytes()


def track_markers_cdr_matches(factory: Any) -> bool:
    """Whether :func:`track_markers_cdr` gives the MarkerArray of ``factory``'s message types:
    for a :class:`RosbagsFactory` the bytes its typestore serialises (padding zeroed alike),
    for rclpy the message read back equal to :func:`make_track_markers` (trails included).
    False on any difference or error: the caller then uses message objects."""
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
        if isinstance(factory, RosbagsFactory):
            return bytes(factory.typestore.serialize_cdr(ref, "visualization_msgs/msg/MarkerArray")) == raw
        from rclpy.serialization import deserialize_message

        return bool(deserialize_message(raw, type(ref)) == ref)
    except Exception:
        return False


def track_markers_builder(factory: Any) -> tuple[Any, bool]:
    """``(build, as_cdr)``: ``build(tracks, t_ns, frame_id, history=..., scale=...)`` gives the
    MarkerArray as CDR bytes where :func:`track_markers_cdr_matches` ``factory``'s types, else as
    message objects of ``factory``."""
    if track_markers_cdr_matches(factory):
        return track_markers_cdr, True
    return functools.partial(make_track_markers, factory), False


class _CdrWriter:
    """Little-endian XCDR1 (encapsulation 00 01): values aligned to their size relative to
    the byte after the 4-byte header; sequences are a uint32 count, then the items (aligned
    only when there is at least one, as Fast CDR writes them)."""

    def __init__(self) -> None:
        self._parts: list = [b"\x00\x01\x00\x00"]
        self._n = 0

    def _put(self, b, align: int) -> None:
        pad = -self._n % align
        if pad:
            self._parts.append(bytes(pad))
        self._parts.append(b)
        self._n += pad + len(b)

    def u8(self, v: int) -> None:
        self._put(bytes((v,)), 1)

    def u32(self, v: int) -> None:
        self._put(struct.pack("<I", v), 4)

    def i32s(self, vs) -> None:
        self._put(struct.pack(f"<{len(vs)}i", *vs), 4)

    def f32s(self, vs) -> None:
        self._put(struct.pack(f"<{len(vs)}f", *vs), 4)

    def f64s(self, vs) -> None:
        self._put(struct.pack(f"<{len(vs)}d", *vs), 8)

    def raw(self, buf) -> None:
        """Bytes as they are (a bytes-like object, kept by reference until :meth:`bytes`)."""
        self._put(buf, 1)

    def string(self, s: str) -> None:
        b = s.encode("utf-8") + b"\0"
        self.u32(len(b))
        self._put(b, 1)

    def header(self, sec: int, nsec: int, frame_id: str) -> None:
        self._put(struct.pack("<iI", sec, nsec), 4)
        self.string(frame_id)

    def seq(self, items: np.ndarray, align: int) -> None:
        """A sequence of fixed-size structs given as a 2-D array (one row per item)."""
        self.u32(items.shape[0])
        if items.shape[0]:
            self._put(np.ascontiguousarray(items, "<f8" if align == 8 else "<f4").tobytes(), align)

    def bytes(self) -> bytes:
        return b"".join(self._parts)


DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


def diagnostic_level(level: int) -> Any:
    """DiagnosticStatus.level is a ``byte``: rclpy wants bytes, rosbags an int."""
    return bytes([int(level)])


def make_diagnostics(
    factory: Any,
    t_ns: int,
    name: str,
    hardware_id: str,
    level: int,
    message: str,
    values: Mapping[str, Any] | Iterable[tuple[str, Any]],
) -> Any:
    items = values.items() if isinstance(values, Mapping) else values
    kvs = [factory("diagnostic_msgs/msg/KeyValue", key=str(k), value=_fmt(v)) for k, v in items]
    status = factory(
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=diagnostic_level(level) if getattr(factory, "byte_as_bytes", False) else int(level),
        name=name, message=message, hardware_id=hardware_id, values=kvs,
    )
    return factory("diagnostic_msgs/msg/DiagnosticArray", header=make_header(factory, t_ns, ""), status=[status])


def tracker_diagnostics(
    stats: Mapping[str, Any],
    prev: Mapping[str, Any] | None,
    dt_s: float,
    published: Mapping[str, int] | None = None,
    last_error: str | None = None,
) -> tuple[int, str, list[tuple[str, Any]], dict[str, Any]]:
    """The tracker's diagnostic status from :meth:`TrackingPipeline.stats` (ROS-free, shared
    by the node and ``teto track``). ``prev`` is the dict this function returned last time
    (None at first). Returns (level, message, key/values, new prev)."""
    prev = prev or {"events_in": 0, "lost_messages": 0, "dropped_outputs": 0, "faults_total": 0}
    level, msgs = DIAG_OK, []
    for key, what in (("lost_messages", "event messages lost"), ("dropped_outputs", "outputs dropped (overload)"),
                      ("faults_total", "faults")):
        d = int(stats[key]) - int(prev[key])
        if d > 0:
            level = DIAG_WARN
            msgs.append(f"{d} {what}")
    if stats["messages"] == 0:
        msgs.append("no events yet")
    offset = None
    if stats.get("last_sensor_time_ns") is not None and stats.get("last_ros_time_ns") is not None:
        offset = int(stats["last_ros_time_ns"]) - int(stats["last_sensor_time_ns"])
    vals: list[tuple[str, Any]] = [
        ("events_per_s", (int(stats["events_in"]) - int(prev["events_in"])) / max(dt_s, 1e-9)),
        ("events_in", stats["events_in"]),
        ("messages", stats["messages"]),
        ("lost_messages", stats["lost_messages"]),
        ("outputs", stats["outputs"]),
        ("dropped_outputs", stats["dropped_outputs"]),
        ("idle_skipped_outputs", stats.get("idle_skipped_outputs", 0)),
        ("faults", stats["faults_total"]),
        ("time_resets", stats["time_resets"]),
        ("clock_resyncs", stats["clock_resyncs"]),
        ("geometry_changes", stats["geometry_changes"]),
        ("width", stats["width"]),
        ("height", stats["height"]),
        ("backend", stats["backend"]),
        ("last_output_sensor_time_ns", stats.get("last_sensor_time_ns")),
        ("last_output_ros_time_ns", stats.get("last_ros_time_ns")),
        ("sensor_to_ros_offset_ns", offset),
    ]
    for k, v in sorted(dict(stats.get("faults", {})).items()):
        vals.append((f"fault_{k}", v))
    from teto_ros.motion.pipeline import LATENCY_STAGES

    for stage in LATENCY_STAGES:
        lat = stats.get(f"latency_{stage}")
        if lat:
            vals.append((f"{stage}_latency_p50_ms", lat["p50_ms"]))
            vals.append((f"{stage}_latency_p95_ms", lat["p95_ms"]))
    for k, v in (published or {}).items():
        vals.append((f"published_{k}", v))
    if last_error:
        vals.append(("last_error", last_error))
    new_prev = {k: stats[k] for k in ("events_in", "lost_messages", "dropped_outputs", "faults_total")}
    return level, "; ".join(msgs) or "ok", vals, new_prev


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


@dataclass
class OutputTopic:
    """One published output: relative topic name and message type."""

    name: str
    msgtype: str


# every output the tracker publishes (relative to the node's private namespace)
OUTPUT_TOPICS: tuple[OutputTopic, ...] = (
    OutputTopic("flow", "sensor_msgs/msg/Image"),
    OutputTopic("flow_viz", "sensor_msgs/msg/Image"),
    OutputTopic("motion_mask", "sensor_msgs/msg/Image"),
    OutputTopic("tracks", "sensor_msgs/msg/PointCloud2"),
    OutputTopic("tracks_markers", "visualization_msgs/msg/MarkerArray"),
    OutputTopic("tracks_viz", "sensor_msgs/msg/Image"),
    OutputTopic("event_frame", "sensor_msgs/msg/Image"),
)


# --------------------------------------------------------------------------- raw EventPacket intake
#
# The live node takes event_camera_msgs/EventPacket as serialised CDR bytes (rclpy
# ``raw=True``) and parses the few fixed fields itself: no Python message object and no
# copy of the payload per packet (``events`` is a zero-copy numpy view of the bytes).
#
#   std_msgs/Header header   (builtin_interfaces/Time stamp: int32 sec, uint32 nanosec; string frame_id)
#   uint32 height, uint32 width, uint64 seq, uint64 time_base, string encoding,
#   bool is_bigendian, uint8[] events
#
# CDR: a 4-byte encapsulation header (0x00 0x01 = XCDR1 little endian, 0x00 0x07 = XCDR2
# little endian; 0x00 0x00 / 0x00 0x06 big endian), then the fields aligned to their size
# relative to the byte after the header (XCDR2 aligns 8-byte values to 4 only); strings are
# uint32 length (including the NUL) + bytes; sequences uint32 count + items.

EVENT_PACKET_TYPE = "event_camera_msgs/msg/EventPacket"

# encapsulation id (2nd byte) -> (struct byte order, alignment of 8-byte values)
_CDR_KINDS = {0x01: ("<", 8), 0x07: ("<", 4), 0x00: (">", 8), 0x06: (">", 4)}


class CdrError(ConversionError):
    """Serialised bytes that are not a well-formed message of the expected type."""


class _Stamp:
    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.sec, self.nanosec = sec, nanosec


class _Header:
    __slots__ = ("stamp", "frame_id")

    def __init__(self, stamp: _Stamp, frame_id: str) -> None:
        self.stamp, self.frame_id = stamp, frame_id


class EventPacketView:
    """The fields of one EventPacket parsed from CDR (attribute access like the rclpy message).

    ``events`` is a read-only uint8 numpy view into the serialised bytes (no copy).
    """

    __slots__ = ("header", "height", "width", "seq", "time_base", "encoding", "is_bigendian", "events")

    def __repr__(self) -> str:
        return (f"EventPacketView(seq={self.seq}, {self.width}x{self.height}, encoding={self.encoding!r}, "
                f"time_base={self.time_base}, {self.events.shape[0]} bytes)")


_STRINGS: dict[bytes, str] = {}  # frame_id / encoding bytes -> str (a stream repeats the same few)


def _cdr_string(raw, off: int, u32, what: str) -> tuple[str, int]:
    """(string, offset after it) of a CDR string whose uint32 length is at ``off`` (buffer offsets)."""
    n_total = len(raw)
    if off + 4 > n_total:
        raise CdrError(f"EventPacket CDR: truncated before the length of {what} at byte {off} ({n_total} bytes)")
    (n,) = u32.unpack_from(raw, off)
    end = off + 4 + n
    if end > n_total:
        raise CdrError(f"EventPacket CDR: {what} length {n} at byte {off} runs past the end ({n_total} bytes)")
    b = bytes(raw[off + 4:end])
    s = _STRINGS.get(b)
    if s is None:
        if n and b[-1:] != b"\0":
            raise CdrError(f"EventPacket CDR: {what} at byte {off} is not NUL-terminated")
        s = b.rstrip(b"\0").decode("utf-8", "replace")
        if len(_STRINGS) < 256:
            _STRINGS[b] = s
    return s, end


_STRUCTS: dict[str, tuple] = {
    order: (struct.Struct(order + "iI"), struct.Struct(order + "I"), struct.Struct(order + "II"),
            struct.Struct(order + "QQ"))
    for order in "<>"
}


def parse_event_packet_cdr(raw) -> EventPacketView:
    """Parse serialised (CDR) ``event_camera_msgs/msg/EventPacket`` bytes.

    ``raw``: bytes / bytearray / memoryview / uint8 array of the whole serialised message
    (as rclpy gives with ``raw=True``). Raises :class:`CdrError` naming what is wrong and
    the byte offset. The payload is not copied.
    """
    if isinstance(raw, np.ndarray):
        raw = memoryview(np.ascontiguousarray(raw, np.uint8)).cast("B")
    n_total = len(raw)
    if n_total < 4 + 8 + 4:
        raise CdrError(f"EventPacket CDR: message too short ({n_total} bytes)")
    kind = _CDR_KINDS.get(raw[1]) if raw[0] == 0 else None
    if kind is None:
        raise CdrError(f"EventPacket CDR: unsupported encapsulation {bytes(raw[0:2]).hex()} at byte 0 "
                       f"(expected 0001/0007 little endian or 0000/0006 big endian)")
    order, align8 = kind
    s_time, s_u32, s_2u32, s_2u64 = _STRUCTS[order]
    base = 4  # CDR alignment is relative to the byte after the encapsulation header
    sec, nanosec = s_time.unpack_from(raw, base)
    frame_id, off = _cdr_string(raw, base + 8, s_u32, "header.frame_id")
    off = base + ((off - base + 3) & ~3)
    if off + 8 > n_total:
        raise CdrError(f"EventPacket CDR: truncated in height/width at byte {off} ({n_total} bytes)")
    height, width = s_2u32.unpack_from(raw, off)
    off += 8
    off = base + ((off - base + align8 - 1) & ~(align8 - 1))
    if off + 16 > n_total:
        raise CdrError(f"EventPacket CDR: truncated in seq/time_base at byte {off} ({n_total} bytes)")
    seq, time_base = s_2u64.unpack_from(raw, off)
    off += 16  # 4-aligned already
    encoding, off = _cdr_string(raw, off, s_u32, "encoding")
    if off + 1 > n_total:
        raise CdrError(f"EventPacket CDR: truncated before is_bigendian at byte {off} ({n_total} bytes)")
    is_bigendian = raw[off] != 0
    off = base + ((off + 1 - base + 3) & ~3)
    if off + 4 > n_total:
        raise CdrError(f"EventPacket CDR: truncated before the events length at byte {off} ({n_total} bytes)")
    (n,) = s_u32.unpack_from(raw, off)
    off += 4
    if off + n > n_total:
        raise CdrError(f"EventPacket CDR: events length {n} at byte {off - 4} runs past the end ({n_total} bytes)")
    m = EventPacketView()
    m.header = _Header(_Stamp(sec, nanosec), frame_id)
    m.height, m.width, m.seq, m.time_base = height, width, seq, time_base
    m.encoding, m.is_bigendian = encoding, is_bigendian
    m.events = np.frombuffer(raw, np.uint8, count=n, offset=off)
    return m


def patch_stamp_cdr(buf: bytearray, t_ns: int) -> None:
    """Overwrite ``header.stamp`` (the first field of any message starting with a std_msgs/Header)
    of serialised little/big-endian CDR bytes in place."""
    if len(buf) < 12 or buf[0] != 0 or buf[1] not in _CDR_KINDS:
        raise CdrError(f"patch_stamp_cdr: not CDR with a header ({bytes(buf[:2]).hex()}, {len(buf)} bytes)")
    sec, nsec = split_ns(t_ns)
    _STRUCTS[_CDR_KINDS[buf[1]][0]][0].pack_into(buf, 4, sec, nsec)


def stamp_from_cdr(raw) -> int:
    """``header.stamp`` in ns of serialised CDR bytes of a message starting with a std_msgs/Header."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] not in _CDR_KINDS:
        raise CdrError(f"stamp_from_cdr: not CDR with a header ({bytes(raw[:2]).hex()}, {len(raw)} bytes)")
    sec, nsec = _STRUCTS[_CDR_KINDS[raw[1]][0]][0].unpack_from(raw, 4)
    return sec * NS_PER_S + nsec


def image_cdr(fields: Mapping[str, Any], t_ns: int, frame_id: str) -> bytes:
    """A sensor_msgs/Image serialised as XCDR1 little endian (what rclpy publishes as raw bytes),
    from :func:`image_fields`-style fields: one copy of the pixels, no message object.

    Layout: encapsulation 00 01 00 00; stamp (int32, uint32); frame_id; uint32 height, width;
    encoding; uint8 is_bigendian; (4-aligned) uint32 step; uint32 data length + bytes.
    """
    sec, nsec = split_ns(t_ns)
    data = np.ascontiguousarray(np.asarray(fields["data"]).reshape(-1)).view(np.uint8)
    w = _CdrWriter()
    w.header(sec, nsec, str(frame_id))
    w.u32(int(fields["height"]))
    w.u32(int(fields["width"]))
    w.string(str(fields["encoding"]).encode("ascii").decode())  # encodings are ASCII: refuse others
    w.u8(1 if fields.get("is_bigendian") else 0)
    w.u32(int(fields["step"]))
    w.u32(data.shape[0])
    w.raw(memoryview(data))  # not copied here: bytes() joins it once (a 640x480 flow: ~0.7 instead of ~1.6 ms)
    return w.bytes()
