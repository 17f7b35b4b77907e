"""Synthetic event traffic for tests and the live benchmark (ROS-free).

:class:`SyntheticStream` makes a deterministic stream of evt3 packets at a given event
rate: a textured pattern translating at ``velocity`` px/s whose events fire at random
pixels weighted towards its moving stripes, so estimators see real motion and the decoder
real evt3 (TIME_HIGH/LOW, ADDR_Y, ADDR_X / vectors). Vectorised per packet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teto_ros.events.types import EVENT_DTYPE


@dataclass
class Packet:
    """Field values of one event_camera_msgs/EventPacket."""

    seq: int
    stamp_ns: int  # header stamp (ROS time)
    t_first_ns: int  # sensor time of the first event
    width: int
    height: int
    encoding: str
    time_base: int
    payload: bytes
    n_events: int


class SyntheticStream:
    """A deterministic stream of evt3 packets (module docstring).

    Args:
        width: sensor width.
        height: sensor height.
        rate_eps: events per second of sensor time.
        packet_ms: sensor time per packet (ms).
        velocity: pattern velocity (vx, vy) in px/s.
        seed: random seed.
        t0_sensor_ns: sensor time of the first event.
        stripe_px: stripe width of the pattern (px).
    """
    def __init__(self, width: int = 640, height: int = 480, rate_eps: float = 5e6,
                 packet_ms: float = 1.0,
                 velocity=(60.0, -30.0), seed: int = 0, t0_sensor_ns: int = 1_000_000_000,
                 stripe_px: int = 16) -> None:
        from teto_ros.events.codecs import Evt3Encoder

        self.width, self.height = int(width), int(height)
        self.rate = float(rate_eps)
        self.packet_ns = int(packet_ms * 1e6)
        self.vx, self.vy = float(velocity[0]), float(velocity[1])
        self.rng = np.random.default_rng(seed)
        self.t = int(t0_sensor_ns)
        self.seq = 0
        self.stripe = int(stripe_px)
        self.encoder = Evt3Encoder()

    def events(self, n: int, t0: int, t1: int) -> np.ndarray:
        """n events in [t0, t1): on the edges of diagonal stripes moving at (vx, vy)."""
        rng = self.rng
        t = np.sort(rng.integers(t0, max(t1, t0 + 1), n))
        shift_x = self.vx * (t - 1_000_000_000) / 1e9
        shift_y = self.vy * (t - 1_000_000_000) / 1e9
        # a point on a stripe edge: (x - sx) + (y - sy) = k * stripe
        y = rng.integers(0, self.height, n)
        k = rng.integers(-(self.height // self.stripe) - 2, self.width // self.stripe + 2, n)
        x = np.round(k * self.stripe + shift_x + shift_y - y
                     + rng.normal(0, 0.7, n)).astype(np.int64)
        ok = (x >= 0) & (x < self.width)
        # keep the count: out-of-frame ones go to random pixels (noise)
        x = np.where(ok, x, rng.integers(0, self.width, n))
        ev = np.empty(n, EVENT_DTYPE)
        ev["x"] = x
        ev["y"] = y
        ev["polarity"] = (k & 1).astype(np.uint8)
        ev["t"] = t
        return ev

    def next_packet(self, stamp_ns: int | None = None) -> Packet:
        t0, t1 = self.t, self.t + self.packet_ns
        n = int(self.rng.poisson(self.rate * self.packet_ns / 1e9))
        ev = self.events(max(n, 1), t0, t1)
        payload = self.encoder.encode(ev)
        pk = Packet(seq=self.seq, stamp_ns=int(stamp_ns if stamp_ns is not None else t0),
                    t_first_ns=int(ev["t"][0]),
                    width=self.width, height=self.height, encoding="evt3", time_base=0,
                    payload=payload,
                    n_events=len(ev))
        self.seq += 1
        self.t = t1
        return pk


def fill_event_packet(msg, pk: Packet):
    """Fill an rclpy (or any attribute-style) EventPacket from a :class:`Packet`."""
    import array

    sec, nsec = divmod(pk.stamp_ns, 1_000_000_000)
    msg.header.stamp.sec = int(sec)
    msg.header.stamp.nanosec = int(nsec)
    msg.header.frame_id = "event_camera"
    msg.width, msg.height = pk.width, pk.height
    msg.seq = pk.seq
    msg.time_base = pk.time_base
    msg.encoding = pk.encoding
    msg.is_bigendian = False
    buf = array.array("B")
    buf.frombytes(pk.payload)
    msg.events = buf
    return msg
