"""Header stamps: builtin_interfaces/Time (``sec``, ``nanosec``) <-> integer ns (the only copy).

Every module that reads or writes a header stamp goes through these functions.
"""

from __future__ import annotations

from typing import Any

from teto_ros.contract.errors import ConversionError

NS_PER_S = 1_000_000_000


def split_ns(t_ns: int) -> tuple[int, int]:
    """ns since the epoch -> (sec, nanosec) as builtin_interfaces/Time wants them.

    Args:
        t_ns: integer nanoseconds (negative times floor: -1 ns is (-1, 999999999)).

    Returns:
        ``(sec, nanosec)`` with ``nanosec`` in [0, 1e9).

    Raises:
        ConversionError: ``sec`` does not fit the message's int32.
    """
    t_ns = int(t_ns)
    sec, nsec = divmod(t_ns, NS_PER_S)
    if not (-(2**31) <= sec < 2**31):
        raise ConversionError(f"time stamp {t_ns} ns does not fit builtin_interfaces/Time (int32 "
                              "seconds)")
    return int(sec), int(nsec)


def stamp_to_ns(stamp: Any) -> int:
    """A time stamp object -> int ns since the epoch.

    Args:
        stamp: builtin_interfaces/Time-like (``sec``, ``nanosec``; rclpy or rosbags), a ROS 1
            time (``secs``, ``nsecs``) or anything with ``to_nsec()``.

    Returns:
        The time in integer nanoseconds.

    Raises:
        ConversionError: ``stamp`` has none of these forms.
    """
    if hasattr(stamp, "nanosec"):
        return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)
    if hasattr(stamp, "nsecs"):
        return int(stamp.secs) * NS_PER_S + int(stamp.nsecs)
    if hasattr(stamp, "to_nsec"):
        return int(stamp.to_nsec())
    raise ConversionError(f"time stamp of type {type(stamp).__name__} has no sec/nanosec")


def header_stamp_ns(msg: Any) -> int | None:
    """``msg.header.stamp`` in ns, or None when ``msg`` has no header stamp.

    Args:
        msg: any message-like object (rclpy, rosbags or a parsed view).

    Returns:
        The stamp in integer ns since the epoch, None without ``header.stamp``.
    """
    try:
        return stamp_to_ns(msg.header.stamp)
    except (AttributeError, ConversionError):
        return None
