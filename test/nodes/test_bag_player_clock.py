"""bag_player: integer values for double parameters, /clock for use_sim_time, looped
clean stops (issue 10, items 4, 11 and 13)."""

from __future__ import annotations

import signal

import pytest

pytest.importorskip("rclpy", reason="rclpy is not importable (source install/teto_env.sh)")
pytest.importorskip("event_camera_msgs.msg", reason="event_camera_msgs is not importable")

from support.ros import NODE_START_S, Harness, start_node, stop_node  # noqa: E402
from support.bags import EPOCH, make_bag  # noqa: E402


def test_clock_integer_rate_and_looping(tmp_path):
    from event_camera_msgs.msg import EventPacket
    from rosgraph_msgs.msg import Clock

    bag = tmp_path / "b"
    n_ev, _ = make_bag(bag, seconds=0.5, packet_ms=10.0, rate=50_000)
    h = Harness(domain=78)
    h.subscribe("/event_camera/events", EventPacket, reliable=False, depth=1000)
    h.subscribe("/clock", Clock, reliable=False, depth=100)
    # rate:=2 is an integer on the command line: accepted for the double parameter
    player = start_node("bag_player", 78, dict(bag=str(bag), rate=2, loop=True,
                                               publish_clock=True, clock_hz=50,
                                               wait_for_subscribers_s=10.0))
    try:
        assert h.wait_for(lambda: len(h.received["/event_camera/events"]) >= 2 * n_ev + 5, 30.0)
        rc, out = stop_node(player, signal.SIGINT)
        assert rc == 0, out
        assert "Traceback" not in out
        seqs = [m.seq for _, m in h.received["/event_camera/events"]]
        assert seqs.count(seqs[0]) >= 2  # played at least twice
        clocks = [m.clock.sec * 10**9 + m.clock.nanosec for _, m in h.received["/clock"]]
        assert len(clocks) > 10
        assert all(EPOCH + 1_900_000_000 < c < EPOCH + 2_600_000_000 for c in clocks), clocks[:3]
    finally:
        if player.poll() is None:
            player.kill()
        h.close()


def test_double_sigint_and_sigterm_stop_cleanly(tmp_path):
    import time

    bag = tmp_path / "b"
    make_bag(bag, seconds=0.3, packet_ms=10.0, rate=50_000)
    for sigs in ((signal.SIGINT, signal.SIGINT), (signal.SIGTERM,)):
        h = Harness(domain=79)
        player = start_node("bag_player", 79, dict(bag=str(bag), loop=True,
                                                   wait_for_subscribers_s=0.0))
        try:  # signal it once it is playing (its start takes seconds on a loaded machine)
            assert h.wait_for(lambda: h.node.count_publishers("/event_camera/events") > 0,
                              NODE_START_S)
        finally:
            h.close()
        time.sleep(0.5)
        for s in sigs:
            player.send_signal(s)
            time.sleep(0.05)
        rc, out = stop_node(player, sigs[-1])
        assert rc == 0, out
        assert "Traceback" not in out, out


@pytest.mark.slow
def test_tracker_stops_cleanly_while_working():
    """Double SIGINT and SIGTERM while outputs are being computed: exit 0, no traceback (the
    worker thread met an invalid context: RCLError from get_subscription_count)."""
    import time

    from support.ros import NODE_H, NODE_W, SMALL, drive, event_publisher

    from teto_ros.sim.synthetic import SyntheticStream

    for sigs in ((signal.SIGINT, signal.SIGINT), (signal.SIGTERM,)):
        h = Harness(domain=80)
        proc = start_node("tracker_node", 80, {**SMALL, "rate_hz": 30})  # an integer for a double
        try:
            h.subscribe_outputs()
            pub, cls = event_publisher(h)
            assert h.wait_for(lambda: pub.get_subscription_count() > 0, NODE_START_S)
            stream = SyntheticStream(NODE_W, NODE_H, rate_eps=300_000, seed=1)
            drive(h, pub, cls, stream, 20.0, until=lambda: h.count("/tracker_node/flow") >= 3)
            for s in sigs:
                proc.send_signal(s)
                time.sleep(0.05)
            drive(h, pub, cls, stream, 0.5)  # traffic goes on while it stops
            rc, out = stop_node(proc, sigs[-1], timeout=30.0)
        finally:
            if proc.poll() is None:
                proc.kill()
            h.close()
        assert rc == 0, out
        assert "Traceback" not in out and "RCLError" not in out, out


@pytest.mark.slow
def test_tracker_diagnostics_keep_coming_when_sim_time_goes_back():
    """``use_sim_time`` with a looped bag: ``/clock`` jumps back at every loop. The
    ``/diagnostics`` timer runs on the steady clock, so the reports keep coming, stamped in
    sim time (issue 10, item 13: a timer on the sim clock waited for the clock to come back to
    where it had been: one report in 5 minutes)."""
    import time

    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock

    t0 = 1_700_000_000  # s, "bag time"
    h = Harness(domain=81)
    h.subscribe("/diagnostics", DiagnosticArray, depth=100)
    clock_pub = h.node.create_publisher(Clock, "/clock", 10)

    def tick(sec: float) -> None:
        m = Clock()
        m.clock.sec, m.clock.nanosec = int(sec), int(round((sec % 1) * 1e9))
        clock_pub.publish(m)

    node = start_node("tracker_node", 81, dict(use_sim_time=True, diagnostics_period_s=0.2))
    try:
        # the first loop: sim time runs forward from t0 + 30 s until reports arrive
        t_sim = t0 + 30.0
        up = time.monotonic() + NODE_START_S
        while h.count("/diagnostics") < 3 and time.monotonic() < up:
            tick(t_sim)
            t_sim += 0.05
            time.sleep(0.05)
        assert h.count("/diagnostics") >= 3, "tracker_node sent no /diagnostics"
        # the bag loops: /clock goes back 30 s and runs on from there for 3 s of wall time
        n_before = h.count("/diagnostics")
        t_sim = t0 + 0.0
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            tick(t_sim)
            t_sim += 0.05
            time.sleep(0.05)
        after = h.msgs("/diagnostics")[n_before:]
        # 15 periods of 0.2 s: a sim-time timer would send none (its next deadline is 30 s ahead)
        assert len(after) >= 5, f"{len(after)} /diagnostics in 3 s after /clock went back"
        stamps = [d.header.stamp.sec + d.header.stamp.nanosec * 1e-9 for d in after]
        assert all(t0 - 1 < s < t0 + 31 for s in stamps), stamps[:3]  # sim time, not wall time
        assert min(stamps[-3:]) < t0 + 5  # the last ones carry the new loop's time
        rc, out = stop_node(node, signal.SIGINT)
        assert rc == 0, out
        assert "Traceback" not in out, out
    finally:
        if node.poll() is None:
            node.kill()
        h.close()
