"""``python -m teto_ros.bench.live --json``: the tracker under live load over real DDS.

For each geometry (default 640x480 and 1280x720) this starts ``tracker_node`` as a
subprocess (default parameters, i.e. config/tracker.yaml's values), publishes synthetic
evt3 ``event_camera_msgs/EventPacket`` traffic at ``--rate`` events/s (default 5 M) in
``--packet-ms`` packets with driver QoS (BEST_EFFORT, KEEP_LAST(1000)), paced in real time,
while a client *process* of its own (like a real consumer) subscribes to ``~/flow`` only
(``--topic``; so, lazily, nothing else is rendered). Three processes, then: publisher
(this one), tracker_node (with its estimator process) and client. Packets are
generated, encoded and serialised to CDR before the clock starts, so that publishing costs
about what a C++ driver's does (per packet only the header stamp is patched into the bytes;
``--typed`` publishes rclpy message objects instead, the costlier harness of the first
measurements); flow messages are taken as bytes and only their stamp is read. Each packet
is stamped with the wall clock at publication, so a flow message's stamp (the ROS time of its event
time, through the node's TimeSync) is when its last events were published; end-to-end latency is
``receive time - stamp`` (packet published -> flow received; the packet aggregation time
itself is not included). Rates: ``outputs_per_s`` = outputs received / wall time of the
measured publishing (at most ``floor(30 * span) / span``, 29.67 for 3 s, for an exact 30 Hz
node) and ``output_rate_hz`` = (n - 1) / (last - first output stamp). Both the publisher and
tracker_node use ``--dds-profile`` (default config/fastdds_shm.xml, as the launch files do). Also
reported: outputs/s received, the input rate actually achieved, and the node's
own diagnostics (dropped outputs, lost messages, stage latencies).

Prints one JSON object (used by ``teto bench track --live``). This module is ROS-free: the
publisher and the client process (everything rclpy) are :mod:`teto_ros.nodes.live_harness`,
imported when the bench runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from teto_ros.bench import host_info, parse_sizes


def _percentiles(values) -> dict:
    if not len(values):
        return {"p50": None, "p95": None, "n": 0}
    a = np.asarray(values, float)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "n": int(a.size)}


ROOT = Path(__file__).resolve().parents[2]
DDS_PROFILE = ROOT / "config" / "fastdds_shm.xml"


def _child_env(domain: int) -> dict:
    """This environment (FASTDDS_DEFAULT_PROFILES_FILE, set by main, included) for a child
    process on ``domain`` that imports this checkout's teto_ros."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def _start_tracker(domain: int, params: dict) -> subprocess.Popen:
    args = [sys.executable, "-m", "teto_ros.nodes.tracker_node", "--ros-args"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return subprocess.Popen(args, env=_child_env(domain), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _tree_cpu_s(pid: int) -> dict:
    """CPU seconds (user + system, /proc) of process ``pid`` and of its descendants (the
    estimator process): ``{"node": s, "children": s}``; empty without /proc."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    stats = {}
    try:
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as fh:
                        f = fh.read().rsplit(")", 1)[1].split()
                    # (ppid, utime + stime)
                    stats[int(d)] = (int(f[1]), (int(f[11]) + int(f[12])) / tick)
                except (OSError, IndexError, ValueError):
                    continue
    except OSError:
        return {}
    if pid not in stats:
        return {}
    kids, todo = [], [pid]
    while todo:
        p = todo.pop()
        for q, (ppid, _) in stats.items():
            if ppid == p:
                kids.append(q)
                todo.append(q)
    return {"node": stats[pid][1], "children": sum(stats[q][1] for q in kids)}


def run_one(width: int, height: int, rate: float, duration: float, packet_ms: float, domain: int,
            params: dict, warmup: float = 1.0, typed: bool = False, topic: str = "flow",
            start_timeout: float = 120.0) -> dict:
    """One live measurement: start ``tracker_node``, publish, receive, collect.

    Args:
        width: sensor width.
        height: sensor height.
        rate: events per second published.
        duration: measured seconds.
        packet_ms: sensor time per packet (ms).
        domain: ROS domain id of the three processes.
        params: tracker_node parameter overrides.
        warmup: seconds published before the measurement.
        typed: publish rclpy message objects instead of serialised bytes.
        topic: the output topic the client subscribes to.
        start_timeout: seconds to wait for tracker_node and the client to be matched before
            publishing (a loaded machine starts the node slowly).

    Returns:
        The JSON-able result of this geometry (rates, latencies, the node's diagnostics).
    """
    import tempfile

    from teto_ros.nodes.live_harness import TrafficPublisher, make_traffic, receiver_argv
    from teto_ros.sim.synthetic import SyntheticStream

    # ---- traffic, made before the clock starts
    t_gen = time.perf_counter()
    stream = SyntheticStream(width, height, rate_eps=rate, packet_ms=packet_ms, seed=0)
    n_packets = int(round((duration + warmup) * 1000.0 / packet_ms))
    packets = [stream.next_packet() for _ in range(n_packets)]
    msgs = make_traffic(packets, typed)
    gen_s = time.perf_counter() - t_gen

    pub = TrafficPublisher(domain)
    proc = _start_tracker(domain, params)
    rec_dir = tempfile.TemporaryDirectory(prefix="teto_live_bench_")
    rec_path = os.path.join(rec_dir.name, "client.json")
    receiver = subprocess.Popen(receiver_argv(topic, domain, rec_path, typed),
                                env=_child_env(domain), cwd=ROOT, stdin=subprocess.DEVNULL)
    result: dict = {"width": width, "height": height, "target_events_per_s": rate,
                    "packet_ms": packet_ms,
                    "duration_s": duration, "traffic_generation_s": gen_s,
                    "publisher": "typed" if typed else "cdr", "topic": topic}
    try:
        t_end = time.monotonic() + start_timeout
        while time.monotonic() < t_end and not pub.events_matched():
            if proc.poll() is not None:
                raise RuntimeError(f"tracker_node exited early: {proc.stdout.read()}")
            time.sleep(0.05)
        while time.monotonic() < t_end and not pub.output_matched(topic):
            if receiver.poll() is not None:
                raise RuntimeError("the client process exited early")
            time.sleep(0.05)
        if not (pub.events_matched() and pub.output_matched(topic)):
            # measuring now would report a node that never saw the traffic as 0 outputs/s
            raise RuntimeError(
                f"live bench {width}x{height}: tracker_node and the client were not matched on "
                f"the event and ~/{topic} topics within {start_timeout:g} s (--start-timeout; "
                "a loaded machine starts the node slowly)")
        time.sleep(1.0)  # finish matching
        period = packet_ms / 1000.0
        t0 = time.monotonic()
        t_warm = t0 + warmup
        sent_ev = 0
        t_meas0 = None
        late = 0
        for k, (pk, msg) in enumerate(zip(packets, msgs)):
            target = t0 + k * period
            d = target - time.monotonic()
            if d > 0:
                time.sleep(d)
            elif d < -0.05:
                late += 1
            pub.publish(msg, time.time_ns())
            if t_meas0 is None and time.monotonic() >= t_warm:
                t_meas0 = time.monotonic()
                t_meas0_ns = time.time_ns()
                cpu0 = _tree_cpu_s(proc.pid)
            if t_meas0 is not None:
                sent_ev += pk.n_events
        t_pub_end = time.monotonic()
        cpu1 = _tree_cpu_s(proc.pid)
        time.sleep(1.0)  # let the last outputs arrive
        receiver.send_signal(signal.SIGINT)
        receiver.wait(timeout=15)
        with open(rec_path) as fh:
            client = json.load(fh)
        got = [tuple(v) for v in client["outputs"]]
        diags = client["diagnostics"]
        meas = [(r, s) for r, s in got if s >= t_meas0_ns]
        span = t_pub_end - t_meas0
        lat = [(r - s) / 1e6 for r, s in meas]
        result.update({
            "achieved_events_per_s": sent_ev / span if span > 0 else None,
            "packets_sent": len(packets),
            "packets_late_over_50ms": late,
            "outputs": len(meas),
            # received outputs / wall span of the measured publishing: an exact 30 Hz node scores
            # at most floor(30 * span) / span (the tick after the last packet is never due)
            "outputs_per_s": len(meas) / span if span > 0 else None,
            # the rate of the output stamps themselves: (n - 1) / (last - first stamp)
            "output_rate_hz": ((len(meas) - 1) * 1e9 / (meas[-1][1] - meas[0][1])
                               if len(meas) > 1 and meas[-1][1] > meas[0][1] else None),
            "end_to_end_latency_ms": _percentiles(lat),
            "warmup_outputs": sum(1 for _, s in got if s < t_meas0_ns),
        })
        if cpu0 and cpu1 and meas:
            # what the targets mean on an idle 2-core machine: CPU time the node (intake, decode,
            # publish) and its estimator process spent per output while the traffic was measured
            node_s = cpu1["node"] - cpu0["node"]
            est_s = cpu1["children"] - cpu0["children"]
            result["cpu_ms_per_output"] = {
                "node": round(node_s * 1e3 / len(meas), 2),
                "estimator_process": round(est_s * 1e3 / len(meas), 2),
                "total": round((node_s + est_s) * 1e3 / len(meas), 2),
                "total_cores_busy": round((node_s + est_s) / span, 3) if span > 0 else None,
                "note": "process CPU time (/proc utime+stime, 10 ms ticks) over the measured span"}
        if diags:
            d = diags[-1]

            def num(key):
                try:
                    return float(d[key])
                except (KeyError, ValueError):
                    return None

            result["node"] = {k: num(k) for k in (
                "lost_messages", "dropped_outputs", "outputs", "faults", "messages",
                "decode_latency_p50_ms", "stack_latency_p50_ms", "estimate_latency_p50_ms",
                "estimate_latency_p95_ms", "total_latency_p50_ms", "total_latency_p95_ms",
                "end_to_end_latency_p50_ms", "end_to_end_latency_p95_ms", "publish_latency_p50_ms",
                "publish_latency_p95_ms", "intake_callbacks", "intake_taken")}
            result["node"]["faults_by_kind"] = {k[len("fault_"):]: num(k) for k in d
                                                if k.startswith("fault_")}
            # events/s is a 1 Hz rate: the last report may come after publishing ended, so take
            # the median of the reports received while the measured traffic was flowing (the
            # warm-up before it runs at the same rate)
            t_end_ns = t_meas0_ns + int(span * 1e9)
            rates = sorted(float(r["events_per_s"]) for r in diags
                           if "events_per_s" in r
                           and t_meas0_ns <= r.get("_received_ns", 0) <= t_end_ns)
            result["node"]["events_per_s"] = rates[len(rates) // 2] if rates else None
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        result["tracker_exit_code"] = proc.returncode
        if receiver.poll() is None:
            receiver.kill()
            receiver.wait()
        rec_dir.cleanup()
        pub.close()
    return result


def main(argv: list[str] | None = None) -> int:
    """``python -m teto_ros.bench.live``: measure each ``--sizes`` geometry, print the JSON.

    Args:
        argv: the command line (None: ``sys.argv[1:]``).

    Returns:
        The exit code.
    """
    ap = argparse.ArgumentParser(prog="python -m teto_ros.bench.live",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print the JSON on one line (default: "
                                                        "indented)")
    ap.add_argument("--rate", type=float, default=5e6, help="events per second (default 5e6)")
    ap.add_argument("--duration", type=float, default=3.0,
                    help="measured seconds per geometry (default 3)")
    ap.add_argument("--packet-ms", type=float, default=1.0,
                    help="event time per packet (default 1 ms, driver-like)")
    ap.add_argument("--sizes", default="640x480,1280x720", help="comma-separated WxH list")
    ap.add_argument("--backend", default="classical")
    ap.add_argument("--domain", type=int, default=int(os.environ.get("TETO_BENCH_DOMAIN", "91")))
    ap.add_argument("--typed", action="store_true",
                    help="publish rclpy message objects and deserialise every flow image (the "
                         "costlier harness of earlier measurements) instead of pre-serialised CDR "
                         "bytes and stamp-only flow parsing")
    ap.add_argument("--topic", choices=("flow", "tracks"), default="flow",
                    help="the one output topic subscribed and timed (default flow: a W x H x "
                         "8-byte image per output; tracks: a small PointCloud2, so the cost of "
                         "moving the flow image through DDS is left out)")
    ap.add_argument("--dds-profile", default=str(DDS_PROFILE),
                    help="Fast DDS XML profile for the publisher and tracker_node (default: "
                         "config/fastdds_shm.xml, as the launch files use; 'none' = Fast DDS "
                         "defaults, a 512 KB shared-memory segment)")
    # internal: the client process
    ap.add_argument("--param", action="append", default=[],
                    help="extra tracker parameter NAME:=VALUE")
    ap.add_argument("--start-timeout", type=float, default=120.0,
                    help="seconds to wait for tracker_node to be up and matched before "
                         "publishing (default 120); not matched by then is an error")
    args = ap.parse_args(argv)
    if args.dds_profile != "none":  # read when the first participant is made: before rclpy.init
        os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = args.dds_profile
    else:
        os.environ.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
    try:  # the DDS side (rclpy, event_camera_msgs) is in nodes/live_harness.py
        import teto_ros.nodes.live_harness  # noqa: F401
    except ImportError as exc:
        print(json.dumps({"skipped": f"ROS environment not available ({exc}); source "
                                     "install/teto_env.sh"}))
        return 0
    params = {"backend": args.backend}
    for p in args.param:
        k, _, v = p.partition(":=")
        params[k] = v
    results = []
    host = host_info()
    for i, (w, h) in enumerate(parse_sizes(args.sizes, min_side=32)):
        try:
            results.append(run_one(w, h, args.rate, args.duration, args.packet_ms, args.domain + i,
                                   params, typed=args.typed, topic=args.topic,
                                   start_timeout=args.start_timeout))
        except RuntimeError as exc:  # the node did not start or exited: one line, exit 1
            print(f"teto_ros.bench.live: error: {exc}", file=sys.stderr)
            return 1
    if hasattr(os, "getloadavg"):  # absolute rates mean little under load: say what it was
        host["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    report = {"target": "track_live", "host": host, "backend": args.backend, "params": params,
              "dds_profile": args.dds_profile, "results": results}
    # --json: one line (callers parse the last line); otherwise indented
    print(json.dumps(report) if args.json else json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
