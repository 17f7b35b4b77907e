"""Build (and take apart) message objects as rosbags dataclasses, for writing bags.

These are the offline counterparts of the rclpy messages the nodes publish: same field
names, so code that fills a message works on both. All builders take times in integer
nanoseconds. Array payloads are passed as numpy arrays without per-element Python work
(except the legacy per-event arrays, whose message format is one object per event).
"""

from __future__ import annotations

import numpy as np

from teto_ros.io.typestore import Typestore, default_typestore, normalize_msgtype

__all__ = [
    "msg_class",
    "time_msg",
    "time_to_ns",
    "header",
    "event_packet",
    "legacy_event_array",
    "legacy_event_array_to_numpy",
    "image",
    "image_to_numpy",
    "pointcloud2",
    "pointcloud2_to_numpy",
    "IMAGE_ENCODINGS",
]


class MessageBuildError(ValueError):
    """Bad arguments for a message builder."""


def msg_class(msgtype: str, store: Typestore | None = None):
    """The rosbags dataclass of ``msgtype`` (either spelling)."""
    store = store or default_typestore()
    name = normalize_msgtype(msgtype)
    try:
        return store.types[name]
    except KeyError:
        raise MessageBuildError(f"message type {name!r} is not in the typestore") from None


def time_msg(t_ns: int, store: Typestore | None = None):
    """builtin_interfaces/msg/Time from integer ns (negative times floor to sec < 0)."""
    t_ns = int(t_ns)
    sec, nsec = divmod(t_ns, 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise MessageBuildError(f"time {t_ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return msg_class("builtin_interfaces/msg/Time", store)(sec=sec, nanosec=nsec)


def time_to_ns(stamp) -> int:
    """Integer ns of a Time (rosbags or rclpy: ``sec``/``nanosec``)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(stamp_ns: int = 0, frame_id: str = "", store: Typestore | None = None):
    """std_msgs/msg/Header (a ROS 1 store's Header gets ``seq=0``)."""
    cls = msg_class("std_msgs/msg/Header", store)
    if "seq" in cls.__dataclass_fields__:
        return cls(seq=0, stamp=time_msg(stamp_ns, store), frame_id=str(frame_id))
    return cls(stamp=time_msg(stamp_ns, store), frame_id=str(frame_id))


def event_packet(
    payload,
    width: int,
    height: int,
    encoding: str = "evt3",
    seq: int = 0,
    time_base: int = 0,
    stamp_ns: int = 0,
    frame_id: str = "",
    msgtype: str = "event_camera_msgs/msg/EventPacket",
    store: Typestore | None = None,
):
    """event_camera_msgs/msg/EventPacket (or event_array_msgs/msg/EventArray via ``msgtype``).

    ``payload``: the encoded bytes (bytes, bytearray, memoryview or a numpy array; viewed as uint8).
    """
    if isinstance(payload, np.ndarray):
        events = np.ascontiguousarray(payload).view(np.uint8).reshape(-1)
    else:
        events = np.frombuffer(bytes(payload), dtype=np.uint8)
    for name, value, bits in (("width", width, 32), ("height", height, 32), ("seq", seq, 64), ("time_base", time_base, 64)):
        if not 0 <= int(value) < 2**bits:
            raise MessageBuildError(f"event_packet: {name}={value} is out of range for uint{bits}")
    return msg_class(msgtype, store)(
        header=header(stamp_ns, frame_id, store),
        height=int(height),
        width=int(width),
        seq=int(seq),
        time_base=int(time_base),
        encoding=str(encoding),
        is_bigendian=False,
        events=events,
    )


def legacy_event_array(
    events: np.ndarray,
    width: int,
    height: int,
    stamp_ns: int = 0,
    frame_id: str = "",
    msgtype: str = "dvs_msgs/msg/EventArray",
    store: Typestore | None = None,
):
    """dvs_msgs/msg/EventArray or prophesee_event_msgs/msg/EventArray from an EVENT_DTYPE array.

    The message format has one object per event, so this is for small test/legacy data only.
    """
    store = store or default_typestore()
    name = normalize_msgtype(msgtype)
    pkg = name.split("/")[0]
    ev_cls = msg_class(f"{pkg}/msg/Event", store)
    time_cls = msg_class("builtin_interfaces/msg/Time", store)
    sec, nsec = np.divmod(np.asarray(events["t"], dtype=np.int64), 1_000_000_000)
    xs, ys, ps = events["x"].tolist(), events["y"].tolist(), events["polarity"].tolist()
    objs = [
        ev_cls(x=x, y=y, ts=time_cls(sec=s, nanosec=n), polarity=bool(p))
        for x, y, s, n, p in zip(xs, ys, sec.tolist(), nsec.tolist(), ps)
    ]
    return msg_class(name, store)(header=header(stamp_ns, frame_id, store), height=int(height), width=int(width), events=objs)


def legacy_event_array_to_numpy(msg) -> np.ndarray:
    """EVENT_DTYPE array of a legacy per-event EventArray (dvs/prophesee; rosbags or rclpy)."""
    from teto_ros.events.types import EVENT_DTYPE

    evs = msg.events
    out = np.empty(len(evs), dtype=EVENT_DTYPE)
    if len(evs):
        out["x"] = [e.x for e in evs]
        out["y"] = [e.y for e in evs]
        out["polarity"] = [1 if e.polarity else 0 for e in evs]
        out["t"] = [int(e.ts.sec) * 1_000_000_000 + int(e.ts.nanosec) for e in evs]
    return out


# name -> (numpy dtype, channels)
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


def image(
    array: np.ndarray,
    encoding: str | None = None,
    stamp_ns: int = 0,
    frame_id: str = "",
    store: Typestore | None = None,
):
    """sensor_msgs/msg/Image from an (H, W) or (H, W, C) array.

    Without ``encoding``: uint8 -> mono8/rgb8/rgba8, uint16 -> mono16, float32 -> 32FC1/2/3,
    float64 (H, W) -> 64FC1.
    """
    a = np.asarray(array)
    if a.ndim not in (2, 3):
        raise MessageBuildError(f"image: expected an (H, W) or (H, W, C) array, got shape {a.shape}")
    channels = 1 if a.ndim == 2 else a.shape[2]
    if encoding is None:
        kind = {np.dtype("u1"): {1: "mono8", 3: "rgb8", 4: "rgba8"},
                np.dtype("u2"): {1: "mono16"},
                np.dtype("f4"): {1: "32FC1", 2: "32FC2", 3: "32FC3"},
                np.dtype("f8"): {1: "64FC1"}}.get(a.dtype.newbyteorder("=") if a.dtype.byteorder not in "=|" else a.dtype, {})  # fmt: skip
        encoding = kind.get(channels)
        if encoding is None:
            raise MessageBuildError(f"image: no encoding for dtype {a.dtype} with {channels} channel(s); pass encoding=")
    if encoding not in IMAGE_ENCODINGS:
        raise MessageBuildError(f"image: unsupported encoding {encoding!r}; supported: {sorted(IMAGE_ENCODINGS)}")
    dtype, want_ch = IMAGE_ENCODINGS[encoding]
    if channels != want_ch:
        raise MessageBuildError(f"image: encoding {encoding} needs {want_ch} channel(s), array has {channels}")
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    h, w = a.shape[:2]
    return msg_class("sensor_msgs/msg/Image", store)(
        header=header(stamp_ns, frame_id, store),
        height=int(h),
        width=int(w),
        encoding=encoding,
        is_bigendian=0,
        step=int(w * a.itemsize * channels),
        data=a.view(np.uint8).reshape(-1),
    )


def image_to_numpy(msg) -> np.ndarray:
    """(H, W) or (H, W, C) array of a sensor_msgs/Image (honours ``step`` padding)."""
    if msg.encoding not in IMAGE_ENCODINGS:
        raise MessageBuildError(f"image_to_numpy: unsupported encoding {msg.encoding!r}")
    dtype, ch = IMAGE_ENCODINGS[msg.encoding]
    dt = np.dtype(dtype)
    if msg.is_bigendian and dt.itemsize > 1:
        dt = dt.newbyteorder(">")
    raw = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    row = msg.width * ch * dt.itemsize
    if msg.step < row or raw.size < msg.step * msg.height:
        raise MessageBuildError(
            f"image_to_numpy: {msg.encoding} image {msg.width}x{msg.height} with step {msg.step} "
            f"needs {msg.step * msg.height} bytes, has {raw.size}"
        )
    rows = raw[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    arr = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width, ch)
    return arr[:, :, 0] if ch == 1 else arr


_PF = {  # numpy kind/size -> PointField datatype
    ("i", 1): 1, ("u", 1): 2, ("i", 2): 3, ("u", 2): 4, ("i", 4): 5, ("u", 4): 6, ("f", 4): 7, ("f", 8): 8,
}  # fmt: skip
_PF_INV = {v: k for k, v in _PF.items()}


def pointcloud2(
    points: np.ndarray,
    stamp_ns: int = 0,
    frame_id: str = "",
    store: Typestore | None = None,
):
    """sensor_msgs/msg/PointCloud2 (unorganised, height 1) from a 1-D structured array.

    Each field must be a scalar little-endian int/uint/float of 1, 2, 4 or 8 bytes
    (e.g. dtype [('x','<f4'),('y','<f4'),('z','<f4'),('rgb','<u4')]).
    """
    p = np.asarray(points)
    if p.dtype.names is None or p.ndim != 1:
        raise MessageBuildError(f"pointcloud2: expected a 1-D structured array, got dtype {p.dtype}, shape {p.shape}")
    pf_cls = msg_class("sensor_msgs/msg/PointField", store)
    fields = []
    for name in p.dtype.names:
        ft, off = p.dtype.fields[name][:2]
        key = (ft.kind, ft.itemsize)
        if ft.shape or key not in _PF or (ft.itemsize > 1 and ft.byteorder == ">"):
            raise MessageBuildError(f"pointcloud2: field {name!r} has unsupported dtype {ft}")
        fields.append(pf_cls(name=name, offset=int(off), datatype=_PF[key], count=1))
    p = np.ascontiguousarray(p)
    return msg_class("sensor_msgs/msg/PointCloud2", store)(
        header=header(stamp_ns, frame_id, store),
        height=1,
        width=int(p.shape[0]),
        fields=fields,
        is_bigendian=False,
        point_step=int(p.dtype.itemsize),
        row_step=int(p.dtype.itemsize * p.shape[0]),
        data=p.view(np.uint8).reshape(-1),
        is_dense=True,
    )


def pointcloud2_to_numpy(msg) -> np.ndarray:
    """Structured array (height*width points) of a PointCloud2 (little-endian fields)."""
    if msg.is_bigendian:
        raise MessageBuildError("pointcloud2_to_numpy: big-endian clouds are not supported")
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF_INV:
            raise MessageBuildError(f"pointcloud2_to_numpy: field {f.name!r} has unknown datatype {f.datatype}")
        kind, size = _PF_INV[f.datatype]
        names.append(f.name)
        formats.append((f"<{kind}{size}", (f.count,)) if f.count > 1 else f"<{kind}{size}")
        offsets.append(f.offset)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    raw = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    n = msg.width * msg.height
    if raw.size < n * msg.point_step:
        raise MessageBuildError(f"pointcloud2_to_numpy: {n} points of {msg.point_step} bytes need more than {raw.size} bytes")
    return raw[: n * msg.point_step].view(dt).copy()
