"""A driver-like recording for the bag_player tests (written by the tests themselves)."""

from __future__ import annotations

import numpy as np

from teto_ros.contract.messages import RosbagsFactory, image_fields, make_header, make_image
from teto_ros.sim.synthetic import SyntheticStream

#: frame size of the recording, and its ROS epoch (log time = EPOCH + sensor time)
W, H = 200, 150
EPOCH = 1_750_000_000_000_000_000


def make_bag(path, seconds=1.5, storage="mcap", packet_ms=2.0, rate=300_000):
    """A driver-like recording: evt3 EventPackets + rgb8 camera frames at 30 Hz."""
    from teto_ros.io.bags import BagWriter

    stream = SyntheticStream(W, H, rate_eps=rate, packet_ms=packet_ms, seed=5,
                             t0_sensor_ns=2_000_000_000)
    with BagWriter(path, storage=storage) as w:
        f = RosbagsFactory(w.typestore)
        w.add_topic("/event_camera/events", "event_camera_msgs/msg/EventPacket", qos="sensor")
        w.add_topic("/camera/image_raw", "sensor_msgs/msg/Image", qos="reliable")
        n_ev = n_img = 0
        next_img = stream.t
        while stream.t < 2_000_000_000 + seconds * 1e9:
            if stream.t >= next_img:
                img = np.full((H, W, 3), 60, np.uint8)
                img[:, (n_img * 3) % W] = 255
                t = EPOCH + stream.t
                w.write("/camera/image_raw", t,
                        make_image(f, image_fields(img, "rgb8"), t, "camera"))
                n_img += 1
                next_img += 33_333_333
            pk = stream.next_packet()
            t = EPOCH + pk.t_first_ns
            msg = f("event_camera_msgs/msg/EventPacket", header=make_header(f, t, "event_camera"),
                    height=H, width=W, seq=pk.seq, time_base=0, encoding="evt3",
                    is_bigendian=False,
                    events=np.frombuffer(pk.payload, np.uint8))
            w.write("/event_camera/events", t, msg)
            n_ev += 1
    return n_ev, n_img
