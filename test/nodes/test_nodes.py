"""tracker_node over real DDS: QoS, every output topic, stamps, bad input, parameters, shutdown."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

pytestmark = pytest.mark.ros  # every test here runs the node over DDS
pytest.importorskip("rclpy", reason="rclpy is not importable (make setup; source "
                                    "install/teto_env.sh)")
pytest.importorskip("event_camera_msgs.msg", reason="event_camera_msgs is not importable (source "
                                                    "install/teto_env.sh)")

from support.ros import (  # noqa: E402
    NODE_H,
    NODE_START_S,
    NODE_W,
    OFFSET_NS,
    SMALL,
    Harness,
    drive,
    event_publisher,
    start_node,
    stop_node,
)

from teto_ros.contract.messages import cloud_to_records, image_to_array  # noqa: E402
from teto_ros.contract.stamps import stamp_to_ns  # noqa: E402
from teto_ros.sim.synthetic import SyntheticStream  # noqa: E402

W, H = NODE_W, NODE_H


def _restart_driver(h, pub, stream, seconds, n_more):
    """A driver restart: a new publisher; drive ``stream`` until ``n_more`` more flows arrived.
    Returns (publisher, message class, flow count before)."""
    h.node.destroy_publisher(pub)
    pub, cls = event_publisher(h)
    assert h.wait_for(lambda: pub.get_subscription_count() > 0, 10.0)
    n_flow = h.count("/tracker_node/flow")
    drive(h, pub, cls, stream, seconds, until=lambda: h.count("/tracker_node/flow") > n_flow
           + n_more)
    return pub, cls, n_flow


@pytest.mark.slow
def test_best_effort_driver_reaches_node_and_every_output_is_published():
    h = Harness(domain=71)
    proc = start_node("tracker_node", 71, SMALL)
    try:
        topics = h.subscribe_outputs()
        pub, cls = event_publisher(h)
        assert h.wait_for(lambda: pub.get_subscription_count() > 0,
                          NODE_START_S), "tracker never subscribed"
        stream = SyntheticStream(W, H, rate_eps=400_000, seed=1)
        drive(h, pub, cls, stream, 12.0,
               until=lambda: all(h.count(t) >= 3 for t in topics) and h.count("/diagnostics") >= 1)
        missing = [t for t in topics + ["/diagnostics"] if h.count(t) == 0]
        assert not missing, (f"no messages on {missing}; node output:\n"
                             f"{proc.stdout.read1() if proc.poll() else ''}")
        flow = h.msgs("/tracker_node/flow")[-1]
        assert (flow.encoding, flow.width, flow.height, flow.step) == ("32FC2", W, H, 8 * W)
        assert np.isfinite(image_to_array(flow)).all()
        mask = h.msgs("/tracker_node/motion_mask")[-1]
        assert mask.encoding == "mono8" and set(np.unique(image_to_array(mask))) <= {0, 255}
        for name in ("flow_viz", "tracks_viz", "event_frame"):
            m = h.msgs(f"/tracker_node/{name}")[-1]
            assert (m.encoding, m.width, m.height) == ("rgb8", W, H)
        cloud = h.msgs("/tracker_node/tracks")[-1]
        assert [f.name for f in cloud.fields] == ["id", "x", "y", "visible", "confidence", "age"]
        rec = cloud_to_records(cloud)
        assert 0 < len(rec) <= 24 and (rec["x"] >= 0).all() and (rec["x"] < W).all()
        assert h.msgs("/tracker_node/tracks_markers")[-1].markers[0].action == 3
        # stamps are ROS times of event times on the 30 Hz event clock (TimeSync offset ~
        # OFFSET_NS; it moves by microseconds when evt3 resynchronises after lost packets)
        st = [stamp_to_ns(m.header.stamp) for m in h.msgs("/tracker_node/flow")]
        assert all(abs(s - OFFSET_NS - 1e9) < 100e9 for s in st)
        # the causal mask describes an earlier time than its output and is stamped with it
        # (as `teto track` writes it), never with an output's flow stamp
        mst = [stamp_to_ns(m.header.stamp) for m in h.msgs("/tracker_node/motion_mask")]
        assert mst and not set(mst) & set(st)
        d = np.diff(st)
        period = round(1e9 / 30.0)
        assert (d > 0).all() and np.all(np.abs(d - np.round(d / period) * period) < 0.5e6), d
        assert cloud.header.frame_id == "event_camera"
        # (a /diagnostics message from before the first
        # output may be the newest one: wait for one after)
        assert h.wait_for(lambda: int(h.diag_values().get("outputs", 0)) > 0, 3.0)
        dv = h.diag_values()
        assert int(dv["events_in"]) > 0 and int(dv["outputs"]) > 0 and dv["backend"] == "classical"
        assert abs(int(dv["sensor_to_ros_offset_ns"]) - OFFSET_NS) < 2_000_000
        assert float(dv["end_to_end_latency_p50_ms"]) > 0
        # the estimator runs in a child process of the node (estimator_process, the default)
        kids = open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()
        est_kids = [k for k in kids
                    if b"teto_ros.motion.remote" in open(f"/proc/{k}/cmdline", "rb").read()]
        assert len(est_kids) == 1, kids
        # keep_freed_memory (default true) reaches the estimator process through its environment
        env = open(f"/proc/{est_kids[0]}/environ", "rb").read().split(b"\0")
        assert (b"MALLOC_TRIM_THRESHOLD_=%d" % (512 << 20) in env
                and b"MALLOC_MMAP_THRESHOLD_=%d" % (32 << 20) in env)
    finally:
        rc, out = h.stop(proc)
    assert rc == 0, out
    assert not os.path.exists(f"/proc/{est_kids[0]}"), "the estimator process outlived the node"


@pytest.mark.slow
def test_bad_input_counted_node_stays_up_and_parameters_validated():
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    h = Harness(domain=72)
    proc = start_node("tracker_node", 72, SMALL)
    try:
        h.subscribe_outputs()
        pub, cls = event_publisher(h)
        assert h.wait_for(lambda: pub.get_subscription_count() > 0, NODE_START_S)
        stream = SyntheticStream(W, H, rate_eps=300_000, seed=2)
        rng = np.random.default_rng(0)

        def mutate(k, msg):
            import array

            if k % 50 == 10:  # garbage payload, odd length
                msg.events = array.array("B", rng.integers(0, 256, 333).astype(np.uint8).tobytes())
            elif k % 50 == 20:
                msg.encoding = "bogus"
            elif k % 50 == 30:
                msg.width = 0  # inconsistent geometry
            elif k % 50 == 40:
                return None  # dropped -> seq gap
            return msg

        drive(h, pub, cls, stream, 4.0, mutate=mutate)
        # the driver restarts: a new publisher, seq from 0, sensor time 0.5 s earlier
        restart = SyntheticStream(W, H, rate_eps=300_000, seed=3,
                                  t0_sensor_ns=stream.t - 500_000_000)
        pub, cls, n_flow = _restart_driver(h, pub, restart, 3.0, 5)
        assert proc.poll() is None, "node died on bad input"
        assert h.count("/tracker_node/flow") > n_flow, "no outputs after the restart"
        assert h.wait_for(lambda: int(h.diag_values().get("time_resets", 0)) >= 1, 3.0)
        dv = h.diag_values()
        assert int(dv["faults"]) > 0 and int(dv["lost_messages"]) > 0, dv

        # parameters at run time: refused with a reason, or accepted
        cli = h.node.create_client(SetParameters, "/tracker_node/set_parameters")
        assert cli.wait_for_service(timeout_sec=5.0)

        def set_param(name, ptype, **val):
            req = SetParameters.Request()
            req.parameters = [Parameter(name=name, value=ParameterValue(type=ptype, **val))]
            fut = cli.call_async(req)
            assert h.wait_for(fut.done, 30.0)  # a valid change may start a new estimator process
            return fut.result().results[0]

        r = set_param("bins", ParameterType.PARAMETER_INTEGER, integer_value=0)
        assert not r.successful and "bins" in r.reason
        r = set_param("backend", ParameterType.PARAMETER_STRING, string_value="magic")
        assert not r.successful and "backend" in r.reason
        r = set_param("mask_n_narrow", ParameterType.PARAMETER_INTEGER, integer_value=5_000)
        assert not r.successful and "mask_n_narrow" in r.reason
        r = set_param("backend_options", ParameterType.PARAMETER_STRING, string_value="{not json")
        assert not r.successful and "backend_options" in r.reason and "JSON" in r.reason
        r = set_param("backend_options", ParameterType.PARAMETER_STRING,
                      string_value='{"warp_speed": 9}')
        assert not r.successful and "warp_speed" in r.reason  # the backend refuses unknown options
        # a valid change rebuilds the estimator (a new estimator process) while the node runs on
        r = set_param("backend_options", ParameterType.PARAMETER_STRING,
                      string_value='{"refine_iters": 1, "bins": [-3, -2]}')
        assert r.successful, r.reason
        r = set_param("rate_hz", ParameterType.PARAMETER_DOUBLE, double_value=15.0)
        assert r.successful, r.reason
        # a clean restart of the driver (garbage evt3 words above may have decoded to wild times
        # that the TimeSync EMA is still averaging out; a restart resets it): check the new rate
        clean = SyntheticStream(W, H, rate_eps=300_000, seed=4,
                                t0_sensor_ns=restart.t - 500_000_000)
        pub, cls, n_flow = _restart_driver(h, pub, clean, 8.0, 9)
        # the newest outputs come from the clean stream (older ones of the previous stream may
        # still have been in flight when it started)
        st = [stamp_to_ns(m.header.stamp) for m in h.msgs("/tracker_node/flow")[-5:]]
        d = np.diff(st)[1:]
        p15 = round(1e9 / 15.0)
        allst = [(stamp_to_ns(m.header.stamp) - OFFSET_NS) / 1e9
                 for m in h.msgs("/tracker_node/flow")]
        assert (len(st) >= 3 and np.all(np.abs(d - np.round(d / p15) * p15) < 0.5e6)
                and d.min() > 0.5 * p15), (d, n_flow, allst, h.diag_values())
    finally:
        rc, out = stop_node(proc, signal.SIGTERM)
        h.close()
    assert rc == 0, out


@pytest.mark.parametrize("params, needle", [({"bins": 0}, "bins"),
                                            ({"backend": "magic"}, "backend"),
                                            ({"mask_n_narrow": 50_000}, "mask_n_narrow")])
def test_invalid_startup_parameters_refused(params, needle):
    proc = start_node("tracker_node", 73, params)
    try:
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, out
    assert needle in out and "error" in out.lower()


@pytest.mark.slow
def test_legacy_dvs_event_arrays_by_parameter():
    """event_type:=dvs_msgs/msg/EventArray: per-event legacy
    arrays (times are ROS times already)."""
    dvs = pytest.importorskip("dvs_msgs.msg", reason="dvs_msgs is not importable")
    from builtin_interfaces.msg import Time
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    h = Harness(domain=76)
    proc = start_node("tracker_node", 76, dict(SMALL, event_type="dvs_msgs/msg/EventArray",
                                               n_events=5_000,
                                               mask_n_wide=500, mask_n_narrow=50,
                                               event_topic="/dvs/events"))
    try:
        h.subscribe("/tracker_node/flow", __import__("sensor_msgs.msg", fromlist=["Image"]).Image)
        pub = h.node.create_publisher(dvs.EventArray, "/dvs/events",
                                      QoSProfile(depth=100,
                                                 reliability=ReliabilityPolicy.BEST_EFFORT))
        assert h.wait_for(lambda: pub.get_subscription_count() > 0, NODE_START_S)
        stream = SyntheticStream(W, H, rate_eps=40_000, packet_ms=5.0, seed=4)

        def next_array():
            ev = stream.events(200, stream.t, stream.t + 5_000_000)
            stream.t += 5_000_000
            msg = dvs.EventArray(width=W, height=H)
            msg.header.stamp = Time(sec=int(ev["t"][0] // 10**9), nanosec=int(ev["t"][0] % 10**9))
            msg.events = [dvs.Event(x=int(x), y=int(y), polarity=bool(p),
                                    ts=Time(sec=int(t // 10**9), nanosec=int(t % 10**9)))
                          for x, y, p, t in zip(ev["x"].tolist(), ev["y"].tolist(),
                                                ev["polarity"].tolist(),
                                                ev["t"].tolist())]
            return msg

        h.publish_paced(pub, next_array, 0.005, lambda: h.count("/tracker_node/flow") >= 5)
        h.assert_images("/tracker_node/flow", 3, (W, H))
        # legacy times are ROS times: stamps equal the event times of the outputs (offset 0)
        st = [stamp_to_ns(m.header.stamp) for m in h.msgs("/tracker_node/flow")]
        assert all(1_000_000_000 < s < stream.t + 1 for s in st)
    finally:
        rc, out = h.stop(proc)
    assert rc == 0, out


@pytest.mark.slow
def test_live_bench_runs_and_reports_json():
    """The live benchmark end to end on a tiny load (numbers
    are not asserted, only their presence)."""
    import json
    import subprocess
    import sys

    from support.ros import ROOT, domain_id, node_env

    proc = subprocess.run([sys.executable, "-m", "teto_ros.bench.live", "--json", "--sizes",
                           "160x120",
                           "--duration", "1.5", "--rate", "200000", "--packet-ms", "2",
                           "--domain", str(domain_id(78)),
                           "--param", "n_events:=20000"],
                          cwd=ROOT, env=node_env(78), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads(proc.stdout.strip().splitlines()[-1])
    (r,) = rep["results"]
    assert (r["width"], r["height"], r["tracker_exit_code"]) == (160, 120, 0)
    assert r["outputs"] > 0 and r["outputs_per_s"] > 0 and r["end_to_end_latency_ms"]["p50"] > 0
    assert r["achieved_events_per_s"] > 0 and "estimate_latency_p50_ms" in r["node"]
    # the client is its own process; the stamps of the received outputs run at the 30 Hz clock
    assert rep["dds_profile"].endswith("fastdds_shm.xml") and 20 < r["output_rate_hz"] <= 30.5
    assert rep["host"]["cpu_count"] >= 1 and rep["host"]["cpu_model"]
    assert r["node"]["lost_messages"] == 0
    # process CPU of the node and its estimator per output (what the targets mean when idle)
    cpu = r["cpu_ms_per_output"]
    assert cpu["total"] > 0
    assert cpu["total"] == pytest.approx(cpu["node"] + cpu["estimator_process"], abs=0.02)
    assert "loadavg_1min_at_end" in rep["host"]
    # the node's events/s is taken from the reports during the traffic, not the last one (after it)
    assert 0.7 * 200000 < r["node"]["events_per_s"] < 1.3 * 200000
