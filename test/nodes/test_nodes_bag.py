"""bag_player + tracker_node as separate processes over real DDS (loopback)."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros  # every test here runs the node over DDS
pytest.importorskip("rclpy", reason="rclpy is not importable (make setup; source "
                                    "install/teto_env.sh)")
pytest.importorskip("event_camera_msgs.msg", reason="event_camera_msgs is not importable (source "
                                                    "install/teto_env.sh)")

from support.bags import EPOCH, make_bag  # noqa: E402
from support.ros import NODE_START_S, Harness, start_node, stop_node  # noqa: E402

from teto_ros.contract.messages import image_to_array  # noqa: E402
from teto_ros.contract.stamps import stamp_to_ns  # noqa: E402


@pytest.mark.slow
def test_bag_player_and_tracker_over_dds(tmp_path):
    bag = tmp_path / "drive"
    make_bag(bag)
    h = Harness(domain=74)
    tracker = start_node("tracker_node", 74, dict(n_events=20_000, rate_hz=30.0, mask_n_wide=2_000,
                                                  mask_n_narrow=200, render_events=5_000,
                                                  max_tracks=16,
                                                  image_topic="/camera/image_raw"))
    player = None
    try:
        topics = h.subscribe_outputs()
        from sensor_msgs.msg import Image

        # reliable, like the player's image publisher: this counts what was played (a best-effort
        # reader of 90 kB frames over default Fast DDS loses most of them on a loaded machine)
        h.subscribe("/camera/image_raw", Image, reliable=True)
        # wait until the tracker's publishers are up before starting the bag
        assert h.wait_for(lambda: h.node.count_publishers("/tracker_node/flow") > 0, NODE_START_S)
        # the player starts paused: it publishes nothing until this process and the tracker
        # are discovered on both of its topics (on a loaded machine discovery takes seconds,
        # and a best-effort image subscriber matched late sees only the bag's last frames)
        player = start_node("bag_player", 74, dict(bag=str(bag), rate=0.5, paused=True,
                                                   wait_for_subscribers_s=10.0))
        assert h.wait_for(lambda: all(h.node.count_publishers(t) > 0 for t in (
            "/camera/image_raw", "/event_camera/events")), NODE_START_S)
        time.sleep(1.0)
        assert h.count("/camera/image_raw") == 0  # paused: nothing played yet
        assert h.set_parameter("/bag_player", "paused", False).successful
        # half speed: 3 s of wall time for the 1.5 s bag, so that a tracker slowed by a loaded
        # machine still makes its >= 10 outputs (it skips outputs it cannot make in time)
        player_out, _ = player.communicate(timeout=30)
        assert player.returncode == 0, player_out
        assert h.wait_for(lambda: all(h.count(t) > 0 for t in topics), 5.0)
        missing = [t for t in topics if h.count(t) == 0]
        assert not missing, f"nothing on {missing}"
        assert h.count("/camera/image_raw") > 20, (h.count("/camera/image_raw"), player_out)
        flows = h.msgs("/tracker_node/flow")
        assert len(flows) >= 10
        # stamps = bag epoch + sensor time of the outputs (the recorded header stamps)
        st = np.array([stamp_to_ns(m.header.stamp) for m in flows])
        assert ((st > EPOCH + 2_000_000_000) & (st < EPOCH + 3_600_000_000)).all()
        # the overlay uses the camera frame (grey 60 background, not the black event frame)
        viz = image_to_array(h.msgs("/tracker_node/tracks_viz")[-1])
        assert np.median(viz) == 60
        assert h.wait_for(lambda: int(h.diag_values().get("messages", 0)) > 100, 3.0)
    finally:
        if player is not None and player.poll() is None:
            stop_node(player, signal.SIGINT)
        rc, out = stop_node(tracker, signal.SIGINT)
        h.close()
    assert rc == 0, out


def test_bag_player_timing_rate_offset_and_driver_qos(tmp_path):
    from event_camera_msgs.msg import EventPacket

    bag = tmp_path / "drive_sqlite"
    n_ev, _ = make_bag(bag, seconds=1.0, storage="sqlite3", packet_ms=10.0, rate=100_000)
    h = Harness(domain=75)
    # a best-effort subscriber, like the tracker's
    h.subscribe("/event_camera/events", EventPacket, reliable=False, depth=1000)
    player = start_node("bag_player", 75, dict(bag=str(bag), rate=2.0, start_offset_s=0.5,
                                               wait_for_subscribers_s=10.0))
    try:
        from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

        infos = []
        assert h.wait_for(lambda: bool(infos.extend(
            h.node.get_publishers_info_by_topic("/event_camera/events"))
                                       or infos), 15.0)
        assert infos[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert infos[0].qos_profile.durability == DurabilityPolicy.VOLATILE
        out, _ = player.communicate(timeout=30)
        assert player.returncode == 0, out
        got = h.received["/event_camera/events"]
        # offset 0.5 s of a 1 s bag of 10 ms packets -> the last ~50 packets, at twice the speed
        assert 45 <= len(got) <= 51, len(got)
        span = got[-1][0] - got[0][0]
        assert 0.15 < span < 0.5, span
        seqs = [m.seq for _, m in got]
        assert seqs == sorted(seqs) and seqs[-1] == n_ev - 1
    finally:
        if player.poll() is None:
            player.kill()
        h.close()


def test_bag_player_refuses_bad_parameters(tmp_path):
    for params, needle in (({"bag": str(tmp_path / "missing")}, "not found"),
                           ({}, "'bag' is empty")):
        proc = start_node("bag_player", 77, params)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 2, out
        assert needle in out
