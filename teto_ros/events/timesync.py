"""Sensor time -> ROS time.

Event times from evt3 / libcaer are sensor time. Each message carries ``header.stamp`` = host
time when the driver got the first sensor packet of the message, so
``offset = stamp_ns - first_sensor_time_ns_of_message`` maps sensor to ROS time. The offset
is smoothed with an exponential moving average (alpha 0.01), and the filter restarts when the
header time goes backwards (bag loop, driver restart, sim time reset).

The EMA is kept as an integer base (the first sample) plus a float deviation, so that times
of ~1.7e18 ns keep ns resolution.
"""

from __future__ import annotations

import numpy as np


class TimeSyncError(ValueError):
    """to_ros/to_sensor called before any message was seen."""


class TimeSync:
    """Maps sensor time to ROS time through a smoothed stamp offset (module docstring).

    Args:
        alpha: EMA weight of each new offset sample, in (0, 1].
    """
    def __init__(self, alpha: float = 0.01):
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"TimeSync alpha must be in (0, 1], got {alpha}")
        self.alpha = float(alpha)
        self.resets = 0
        self.reset()
        self.resets = 0

    def reset(self) -> None:
        self._base: int | None = None
        self._dev = 0.0
        self.samples = 0
        self.last_stamp_ns: int | None = None
        self.last_sensor_time_ns: int | None = None
        self.resets += 1

    @property
    def initialized(self) -> bool:
        return self._base is not None

    @property
    def offset_ns(self) -> int | None:
        """Current smoothed offset ROS - sensor (ns), None before the first update."""
        if self._base is None:
            return None
        return self._base + int(round(self._dev))

    def update(self, stamp_ns: int, first_sensor_time_ns: int) -> int:
        """Feed one message (header stamp, sensor time of its first event); returns the offset."""
        stamp_ns = int(stamp_ns)
        first_sensor_time_ns = int(first_sensor_time_ns)
        if self.last_stamp_ns is not None and stamp_ns < self.last_stamp_ns:
            self.reset()
        sample = stamp_ns - first_sensor_time_ns
        if self._base is None:
            self._base = sample
            self._dev = 0.0
        else:
            self._dev += self.alpha * ((sample - self._base) - self._dev)
        self.samples += 1
        self.last_stamp_ns = stamp_ns
        self.last_sensor_time_ns = first_sensor_time_ns
        return self.offset_ns

    def to_ros(self, t_sensor_ns):
        """Sensor time (int or int64 array, ns) -> ROS time (same shape)."""
        off = self.offset_ns
        if off is None:
            raise TimeSyncError("TimeSync.to_ros: no message seen yet (call update first)")
        if isinstance(t_sensor_ns, np.ndarray):
            return t_sensor_ns.astype(np.int64) + np.int64(off)
        return int(t_sensor_ns) + off

    def to_sensor(self, t_ros_ns):
        """Inverse of :meth:`to_ros` with the current offset."""
        off = self.offset_ns
        if off is None:
            raise TimeSyncError("TimeSync.to_sensor: no message seen yet (call update first)")
        if isinstance(t_ros_ns, np.ndarray):
            return t_ros_ns.astype(np.int64) - np.int64(off)
        return int(t_ros_ns) - off
