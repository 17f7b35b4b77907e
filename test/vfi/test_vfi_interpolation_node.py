"""interpolation_node: offline bag mode (same frames as teto interpolate) and live mode."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip(
    "rclpy", reason="rclpy is not importable (make setup; source install/teto_env.sh)"
)
pytest.importorskip("event_camera_msgs.msg", reason="event_camera_msgs is not importable")
pytestmark = pytest.mark.ros  # runs rclpy nodes

from teto_ros.commands.interpolate import run_interpolate  # noqa: E402
from teto_ros.contract.messages import image_to_array  # noqa: E402
from teto_ros.io.bags import open_bag  # noqa: E402
from teto_ros.sim.record import write_sim_bag  # noqa: E402
from vfi_support import psnr, truth  # noqa: E402


def _frames(path):
    with open_bag(path) as r:
        return [
            (int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec), image_to_array(m))
            for _, _, _, m in r.messages()
        ]


def test_offline_mode_writes_what_teto_interpolate_writes(translating_sim, tmp_path):
    from teto_ros.nodes.interpolation_node import main

    bag = write_sim_bag(translating_sim, tmp_path / "bag")
    rc = main(
        [
            "interpolation_node",
            "--ros-args",
            "-p",
            f"bag:={bag}",
            "-p",
            f"out_bag:={tmp_path / 'node.mcap'}",
            "-p",
            "factor:=3",
            "-p",
            "backend:=blend",
        ]
    )
    assert rc == 0
    run_interpolate(bag, tmp_path / "cli.mcap", 3, backend="blend", progress=False)
    a, b = _frames(tmp_path / "node.mcap"), _frames(tmp_path / "cli.mcap")
    assert [s for s, _ in a] == [s for s, _ in b] and len(a) == 7
    for (_, x), (_, y) in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_live_mode_publishes_each_interval_on_its_closing_frame(translating_sim):
    """Live mode with its default backend (splat): each interval's new frame, then its
    closing frame, at the right stamps, in order; the new frames follow the motion (closer
    to the simulator's rendering than the cross-fade, which they differ from)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from teto_ros.contract import messages as cv
    from teto_ros.contract.stamps import stamp_to_ns
    from teto_ros.nodes.interpolation_node import InterpolationNode, _image_qos
    from teto_ros.nodes.rclpy_factory import RclpyFactory
    from teto_ros.nodes.tracker_node import event_qos
    from teto_ros.sim.record import make_evt3_encoder

    res = translating_sim
    rclpy.init(
        args=[
            "x",
            "--ros-args",
            "-p",
            "factor:=2",
            "-r",
            "__ns:=/vfi_live_test",
        ]
    )
    try:
        node = InterpolationNode()
        src = Node("vfi_live_source", namespace="/vfi_live_test")
        f = RclpyFactory()
        ev_pub = src.create_publisher(
            f.cls("event_camera_msgs/msg/EventPacket"), "/event_camera/events", event_qos()
        )
        img_pub = src.create_publisher(
            f.cls("sensor_msgs/msg/Image"), "/camera/image_raw", _image_qos()
        )
        got = []
        src.create_subscription(
            f.cls("sensor_msgs/msg/Image"),
            "/vfi_live_test/interpolation_node/image",
            lambda m: got.append((stamp_to_ns(m.header.stamp), cv.image_to_array(m))),
            _image_qos(),
        )
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        ex.add_node(src)
        stop = threading.Event()
        th = threading.Thread(
            target=lambda: [ex.spin_once(timeout_sec=0.05) for _ in iter(stop.is_set, True)]
        )
        th.start()
        time.sleep(1.0)  # discovery
        enc = make_evt3_encoder()
        epoch = 1_700_000_000 * 10**9
        ev = res.events
        seq = -1
        for i, t_img in enumerate(res.frame_times_ns):
            a = np.searchsorted(ev["t"], int(t_img) - 50_000_000 if i else 0)
            b = np.searchsorted(ev["t"], int(t_img), side="right")
            for lo in range(a, b, 5000):
                chunk = ev[lo : min(b, lo + 5000)]
                st = epoch + int(chunk["t"][0])
                seq += 1
                ev_pub.publish(
                    f(
                        "event_camera_msgs/msg/EventPacket",
                        header=cv.make_header(f, st, "cam"),
                        height=120,
                        width=160,
                        seq=seq,  # a message counter: gaps read as lost messages
                        time_base=0,
                        encoding="evt3",
                        is_bigendian=False,
                        events=f.u8(enc.encode(chunk)),
                    )
                )
            time.sleep(0.2)
            img_pub.publish(
                cv.make_image(f, cv.image_fields(res.frames[i], "rgb8"), epoch + int(t_img), "cam")
            )
            time.sleep(0.5)
        deadline = time.time() + 60  # the first interval may compile the splat kernels
        while len(got) < 5 and time.time() < deadline:
            time.sleep(0.1)
        # bad input in live mode: a frame of another size is counted as a fault, named in the
        # diagnostics, and the node goes on
        small = np.zeros((60, 80, 3), np.uint8)
        t_bad = epoch + int(res.frame_times_ns[-1]) + 50_000_000
        img_pub.publish(cv.make_image(f, cv.image_fields(small, "rgb8"), t_bad, "cam"))
        deadline = time.time() + 10
        while node.stats["faults"] < 1 and time.time() < deadline:
            time.sleep(0.1)
        stop.set()
        th.join()
        t = [epoch + int(x) for x in res.frame_times_ns]
        assert [s for s, _ in got] == [t[0], (t[0] + t[1]) // 2, t[1], (t[1] + t[2]) // 2, t[2]]
        assert node.p["backend"] == "splat"
        for k in (0, 2, 4):  # the input frames, unchanged
            np.testing.assert_array_equal(got[k][1], res.frames[k // 2])
        mids = [(res.frame_times_ns[i] + res.frame_times_ns[i + 1]) // 2 for i in (0, 1)]
        for i, (img, gt) in enumerate(zip((got[1][1], got[3][1]), truth(res, mids))):
            cross = ((res.frames[i].astype(np.float32) + res.frames[i + 1]) / 2).round()
            assert np.abs(img.astype(np.float32) - cross).mean() > 5.0  # not the cross-fade
            c = (slice(16, -16), slice(16, -16))
            assert psnr(img[c], gt[c]) > psnr(cross.astype(np.uint8)[c], gt[c]) + 8.0
        level, _, vals = node.diagnostics_values()
        d = dict(vals)
        assert d["intervals"] == 2 and d["frames_out"] == 5 and d["mode"] == "live"
        assert node.stats["faults"] == 1 and "differs from the first image" in node.last_error
        node.shutdown()
    finally:
        rclpy.try_shutdown()
