"""Build (and take apart) message objects as rosbags dataclasses, for writing bags.

These are the offline counterparts of the rclpy messages the nodes publish: same field
names, so code that fills a message works on both. Reading messages back into arrays
(``image_to_array``, ``cloud_to_records``), stamps and the image / PointField tables are
the node's contract (:mod:`teto_ros.contract`). All builders take times in integer
nanoseconds. Array payloads are passed as numpy arrays without per-element Python work
(except the legacy per-event arrays, whose message format is one object per event).
"""

from __future__ import annotations

import numpy as np

from teto_ros.contract.errors import ConversionError
from teto_ros.contract.messages import IMAGE_ENCODINGS, POINTFIELD_OF_DTYPE
from teto_ros.contract.stamps import split_ns, stamp_to_ns
from teto_ros.io.typestore import Typestore, default_typestore, normalize_msgtype

__all__ = [
    "msg_class",
    "time_msg",
    "header",
    "event_packet",
    "legacy_event_array",
    "legacy_event_array_to_numpy",
    "image",
    "pointcloud2",
    "IMAGE_ENCODINGS",
]


class MessageBuildError(ConversionError):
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
    sec, nsec = split_ns(t_ns)
    return msg_class("builtin_interfaces/msg/Time", store)(sec=sec, nanosec=nsec)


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

    ``payload``: the encoded bytes (bytes, bytearray,
    memoryview or a numpy array; viewed as uint8).
    """
    if isinstance(payload, np.ndarray):
        events = np.ascontiguousarray(payload).view(np.uint8).reshape(-1)
    else:
        events = np.frombuffer(bytes(payload), dtype=np.uint8)
    for name, value, bits in (("width", width, 32), ("height", height, 32), ("seq", seq, 64),
                              ("time_base", time_base, 64)):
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
    return msg_class(name, store)(header=header(stamp_ns, frame_id, store), height=int(height),
                                  width=int(width), events=objs)


def legacy_event_array_to_numpy(msg) -> np.ndarray:
    """EVENT_DTYPE array of a legacy per-event EventArray (dvs/prophesee; rosbags or rclpy)."""
    from teto_ros.events.types import EVENT_DTYPE

    evs = msg.events
    out = np.empty(len(evs), dtype=EVENT_DTYPE)
    if len(evs):
        out["x"] = [e.x for e in evs]
        out["y"] = [e.y for e in evs]
        out["polarity"] = [1 if e.polarity else 0 for e in evs]
        out["t"] = [stamp_to_ns(e.ts) for e in evs]
    return out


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
        raise MessageBuildError("image: expected an (H, W) or (H, W, C) array, got shape "
                                f"{a.shape}")
    channels = 1 if a.ndim == 2 else a.shape[2]
    if encoding is None:
        native = a.dtype.newbyteorder("=") if a.dtype.byteorder not in "=|" else a.dtype
        kind = {np.dtype("u1"): {1: "mono8", 3: "rgb8", 4: "rgba8"},
                np.dtype("u2"): {1: "mono16"},
                np.dtype("f4"): {1: "32FC1", 2: "32FC2", 3: "32FC3"},
                np.dtype("f8"): {1: "64FC1"}}.get(native, {})
        encoding = kind.get(channels)
        if encoding is None:
            raise MessageBuildError(f"image: no encoding for dtype {a.dtype} with {channels} "
                                    "channel(s); pass encoding=")
    if encoding not in IMAGE_ENCODINGS:
        raise MessageBuildError(f"image: unsupported encoding {encoding!r}; supported: "
                                f"{sorted(IMAGE_ENCODINGS)}")
    dtype, want_ch = IMAGE_ENCODINGS[encoding]
    if channels != want_ch:
        raise MessageBuildError(f"image: encoding {encoding} needs {want_ch} channel(s), array "
                                f"has {channels}")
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
        raise MessageBuildError("pointcloud2: expected a 1-D structured array, got dtype "
                                f"{p.dtype}, shape {p.shape}")
    pf_cls = msg_class("sensor_msgs/msg/PointField", store)
    fields = []
    for name in p.dtype.names:
        ft, off = p.dtype.fields[name][:2]
        key = (ft.kind, ft.itemsize)
        if ft.shape or key not in POINTFIELD_OF_DTYPE or (ft.itemsize > 1 and ft.byteorder == ">"):
            raise MessageBuildError(f"pointcloud2: field {name!r} has unsupported dtype {ft}")
        fields.append(pf_cls(name=name, offset=int(off), datatype=POINTFIELD_OF_DTYPE[key],
                             count=1))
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
