"""`teto track` (offline pipeline -> bag of the node's
topics + video) and the report (ROS-free)."""

from __future__ import annotations

import json


import numpy as np
import pytest


from support import REPO_ROOT, StopAfter
from teto_ros.cli import main as cli_main  # noqa: E402
from teto_ros.commands.track import run_track  # noqa: E402
from teto_ros.contract.messages import (  # noqa: E402
    RosbagsFactory,
    cloud_to_records,
    image_to_array,
    image_fields,
    make_header,
    make_image,
)
from teto_ros.contract.stamps import stamp_to_ns  # noqa: E402
from teto_ros.contract.topics import OUTPUT_TOPICS  # noqa: E402
from teto_ros.io.bags import BagWriter, open_bag  # noqa: E402
from teto_ros.sim.synthetic import SyntheticStream  # noqa: E402

ROOT = REPO_ROOT
W, H = 160, 120
EPOCH = 1_750_000_000_000_000_000
SMALL = dict(n_events=20_000, mask_n_wide=1_000, mask_n_narrow=100, render_events=3_000,
             max_tracks=16)


def make_bag(path, seconds=0.3, with_images=True, storage="mcap"):
    stream = SyntheticStream(W, H, rate_eps=200_000, packet_ms=2.0, seed=9,
                             t0_sensor_ns=3_000_000_000)
    with BagWriter(path, storage=storage) as w:
        f = RosbagsFactory(w.typestore)
        w.add_topic("/dvs/events", "event_camera_msgs/msg/EventPacket", qos="sensor")
        if with_images:
            w.add_topic("/cam/image", "sensor_msgs/msg/Image", qos="reliable")
        k = 0
        while stream.t < 3_000_000_000 + seconds * 1e9:
            pk = stream.next_packet()
            t = EPOCH + pk.t_first_ns
            if with_images and k % 17 == 0:
                grey = image_fields(np.full((H, W, 3), 90, np.uint8), "rgb8")
                w.write("/cam/image", t, make_image(f, grey, t, "cam"))
            w.write("/dvs/events", t, f("event_camera_msgs/msg/EventPacket",
                                        header=make_header(f, t, "dvs"),
                                         height=H, width=W, seq=pk.seq, encoding="evt3",
                                         events=np.frombuffer(pk.payload, np.uint8)))
            k += 1


def test_track_writes_node_topics_to_single_mcap_and_video(tmp_path):
    bag = tmp_path / "in_bag"
    make_bag(bag)
    out = tmp_path / "tracked.mcap"
    video = tmp_path / "tracked.mp4"
    s = run_track(bag, out, video=video, progress=False, overrides=SMALL, rate=30.0)
    assert out.is_file() and video.is_file()
    assert s["event_topic"] == "/dvs/events" and s["image_topic"] == "/cam/image"
    n = s["outputs"]
    # 0.3 s at 30 Hz of event time (first output one period after the first event)
    assert 7 <= n <= 9
    with open_bag(out) as r:
        types = {t.name: t.msgtype for t in r.topics}
        counts = {t.name: t.count for t in r.topics}
        expect = {f"/tracker_node/{t.name}": t.msgtype for t in OUTPUT_TOPICS}
        expect["/diagnostics"] = "diagnostic_msgs/msg/DiagnosticArray"
        assert types == expect
        assert all(counts[f"/tracker_node/{t.name}"] == n for t in OUTPUT_TOPICS)
        stamps, log_times = [], []
        for topic, _, t_log, msg in r.messages(["/tracker_node/flow", "/tracker_node/tracks"]):
            if topic.endswith("/flow"):
                flow = image_to_array(msg)
                assert flow.shape == (H, W, 2) and flow.dtype == np.float32
                stamps.append(stamp_to_ns(msg.header.stamp))
                log_times.append(t_log)
                assert msg.header.frame_id == "dvs"
            else:
                rec = cloud_to_records(msg)
                assert 0 < len(rec) <= 16
    st = np.array(stamps)
    assert np.array_equal(st, log_times)
    # stamps = bag epoch + output sensor times on the 30 Hz event clock (TimeSync EMA: within 1 us,
    # as evt3 times are whole microseconds while the synthetic stamps are not)
    d = np.diff(st)
    assert np.all(np.abs(d - round(1e9 / 30)) < 1_000), d
    assert st[0] > EPOCH + 3_000_000_000 and st[-1] < EPOCH + 3_400_000_000
    import cv2

    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    ok, frame = cap.read()
    assert ok and frame.shape == (H, 3 * W, 3)
    # no temporary files left beside the outputs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in_bag", "tracked.mcap", "tracked.mp4"]


def test_track_cli_directory_output_sqlite_input_and_errors(tmp_path, capsys):
    bag = tmp_path / "in_sqlite"
    make_bag(bag, seconds=0.15, with_images=False, storage="sqlite3")
    params = tmp_path / "p.yaml"
    params.write_text("tracker_node:\n  ros__parameters:\n"
                      + "".join(f"    {k}: {v}\n" for k, v in SMALL.items()))
    out_dir = tmp_path / "out_dir"
    rc = cli_main(["track", str(bag), "--out", str(out_dir), "--params", str(params), "--rate",
                   "60",
                   "--no-progress"])
    assert rc == 0
    assert "outputs" in capsys.readouterr().out
    assert (out_dir / "metadata.yaml").is_file()
    with open_bag(out_dir) as r:
        assert r.topic("/tracker_node/flow").count >= 7  # 0.15 s at 60 Hz
    # errors: one clear line, exit 1, nothing left behind
    assert cli_main(["track", str(tmp_path / "nope"), "--out", str(tmp_path / "x.mcap")]) == 1
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracker_node:\n  ros__parameters:\n    bins: 0\n")
    assert cli_main(["track", str(bag), "--out", str(tmp_path / "y.mcap"), "--params",
                     str(bad)]) == 1
    assert "bins" in capsys.readouterr().err
    assert cli_main(["track", str(bag), "--out", str(tmp_path / "z.mcap"), "--topic", "/nope",
                     "--no-progress"]) == 1
    assert "/nope" in capsys.readouterr().err
    # a recording shorter than one output period: the error says so, and nothing is written
    short = tmp_path / "short"
    make_bag(short, seconds=0.02, with_images=False)  # 20 ms of events, period 33.3 ms at 30 Hz
    assert cli_main(["track", str(short), "--out", str(tmp_path / "s.mcap"), "--params",
                     str(params),
                     "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert ("no output was produced" in err and "before the first output is due" in err
            and "33.3 ms" in err)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["bad.yaml", "in_sqlite", "out_dir", "p.yaml", "short"]


def test_track_and_report_against_sample_ground_truth(tmp_path):
    sample = ROOT / "bags" / "sample"
    if not (sample / "ground_truth.json").is_file():
        pytest.skip(f"sample bag with ground truth not found at {sample}")
    from teto_ros.eval.report import format_summary, summarize

    out = tmp_path / "s.mcap"
    s = run_track(sample, out, progress=False, max_outputs=5, image_topic="none",
                  overrides=dict(mask_n_wide=10_000))
    assert s["outputs"] == 5 and s["image_topic"] is None
    rep = summarize(out, gt_dir=sample, video=tmp_path / "v.mp4")
    assert rep["outputs"] == 5 and rep["video_frames"] == 5
    assert rep["output_rate_hz_event_time"] == pytest.approx(30.0, rel=1e-6)
    acc = rep["accuracy"]
    assert acc["flow"]["pairs"] == 4
    epe = acc["flow"]["all"]["epe"]
    assert np.isfinite(epe) and 0 <= epe < 3.0
    tap = acc["tap"]
    assert tap["queries"] > 0 and tap["frames"] == 5 and 0.0 <= tap["delta_avg"] <= 1.0
    text = format_summary(rep)
    assert "flow EPE" in text and "delta_avg" in text


def test_a_stop_request_writes_the_outputs_completed_so_far(tmp_path):
    bag = tmp_path / "in_bag"
    make_bag(bag, with_images=False)
    full = run_track(bag, tmp_path / "full.mcap", progress=False, overrides=SMALL)
    with open_bag(bag) as r:
        n_msgs = r.topic("/dvs/events").count
    s = run_track(bag, tmp_path / "cut.mcap", progress=False, overrides=SMALL,
                  stop=StopAfter(n_msgs // 2, "SIGTERM"))
    i = s["interrupted"]
    assert full["interrupted"] is None and i["signal"] == "SIGTERM"
    assert i["messages_read"] == n_msgs // 2 + 1  # the message being handled is finished
    assert 0 < s["outputs"] < full["outputs"]

    def flows(path):
        with open_bag(path) as r:
            return [(t, image_to_array(m)) for _, _, t, m in r.messages(["/tracker_node/flow"])]

    got, want = flows(tmp_path / "cut.mcap"), flows(tmp_path / "full.mcap")
    assert len(got) == s["outputs"]
    for (t_g, f_g), (t_w, f_w) in zip(got, want):  # the same outputs as the full run's
        assert t_g == t_w and np.array_equal(f_g, f_w)
    assert i["ros_time_reached_ns"] == got[-1][0] and i["event_time_reached_ns"] > 3_000_000_000
    assert EPOCH < i["bag_time_reached_ns"] < EPOCH + 3_400_000_000
    with open_bag(bag) as r:
        assert i["bag_offset_s"] == round((i["bag_time_reached_ns"] - r.start_ns) / 1e9, 3)
    assert 0 < i["bag_offset_s"] < 0.3
    # an interrupted run read only part of the bag on purpose: not "incomplete"
    assert s["read"]["complete"] and s["read"]["missing_messages"] == {}
    # stopped before the first output: nothing written, nothing left behind
    s = run_track(bag, tmp_path / "none.mcap", progress=False, overrides=SMALL, stop=StopAfter(0))
    assert s["outputs"] == 0 and s["out"] is None and s["interrupted"]["messages_read"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "full.mcap", "in_bag"]


def test_track_downsampled_images_from_the_parameter_file(tmp_path):
    bag = tmp_path / "in_bag"
    make_bag(bag, seconds=0.15, with_images=False)
    params = tmp_path / "p.yaml"
    params.write_text("tracker_node:\n  ros__parameters:\n    image_downsample: 4\n")
    s = run_track(bag, tmp_path / "o.mcap", progress=False, overrides=SMALL, params_file=params)
    with open_bag(tmp_path / "o.mcap") as r:
        sizes = {topic: (m.width, m.height) for topic, _, _, m in r.messages()
                 if topic != "/diagnostics" and hasattr(m, "encoding")}
    assert s["outputs"] > 0 and set(sizes.values()) == {(W // 4, H // 4)}, sizes
    params.write_text("tracker_node:\n  ros__parameters:\n    image_downsample: 3\n")
    with pytest.raises(ValueError, match="image_downsample"):
        run_track(bag, tmp_path / "x.mcap", progress=False, params_file=params)


def _geometry_bag(path, claims):
    """0.3 s of 160x120 evt3 packets; packet k claims the geometry ``claims(k)``."""
    stream = SyntheticStream(W, H, rate_eps=200_000, packet_ms=2.0, seed=9, t0_sensor_ns=0)
    with BagWriter(path) as w:
        f = RosbagsFactory(w.typestore)
        w.add_topic("/dvs/events", "event_camera_msgs/msg/EventPacket", qos="sensor")
        for k in range(150):
            pk = stream.next_packet()
            t = EPOCH + pk.t_first_ns
            cw, ch = claims(k)
            w.write("/dvs/events", t, f("event_camera_msgs/msg/EventPacket",
                                        header=make_header(f, t, "dvs"), height=ch, width=cw,
                                        seq=pk.seq, encoding="evt3",
                                        events=np.frombuffer(pk.payload, np.uint8)))
    return path


def test_a_bogus_geometry_is_a_clear_fault_not_one_output(tmp_path, capsys):
    """Issue 10 item 2: a bag claiming 65535x480 gave exit 0 with "1 outputs" after swallowed
    OpenCV errors; every message is refused by max_width, and the command says so."""
    bag = _geometry_bag(tmp_path / "wide", lambda k: (65535, 480))
    assert cli_main(["track", str(bag), "--out", str(tmp_path / "o.mcap"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("teto track: error: ") and "\n" not in err, err
    assert "0 events in 150 messages" in err and "65535x480 sensor" in err and "max_width" in err
    # bogus claims in every 10th packet: the rest is tracked, the refusals are counted and named
    bag = _geometry_bag(tmp_path / "some", lambda k: (65535, 480) if k % 10 == 5 else (W, H))
    rc = cli_main(["track", str(bag), "--out", str(tmp_path / "p.mcap"), "--no-progress",
                   "--json"])
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    assert rc == 0 and d["outputs"] >= 7 and d["faults"]["geometry_too_large"] == 15
    assert "geometry_too_large 15 (messages claiming a sensor beyond max_width" in cap.err
    assert not list(tmp_path.glob("o.mcap*"))


def test_estimator_failures_are_an_incomplete_result(tmp_path, capsys, monkeypatch):
    """An estimator that fails (e.g. an OpenCV error) on some outputs: the missing outputs
    are counted and named, and the command exits 3 unless --allow-partial."""
    import cv2

    from teto_ros.motion import pipeline as pl

    real = pl.make_estimator

    def flaky(config, process=False):
        est = real(config, process=process)
        step, calls = est.step, [0]

        def bad_step(*a, **k):
            calls[0] += 1
            if calls[0] % 3 == 0:
                raise cv2.error("OpenCV(4.13) resize.cpp:4065: error: (-215) !ssize.empty()")
            return step(*a, **k)

        est.step = bad_step
        return est

    monkeypatch.setattr(pl, "make_estimator", flaky)
    bag = tmp_path / "in_bag"
    make_bag(bag, with_images=False)
    argv = ["track", str(bag), "--out", str(tmp_path / "o.mcap"), "--no-progress", "--json"]
    rc = cli_main(argv)
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    n_bad = d["faults"]["estimator:error"]
    assert rc == 3 and n_bad >= 2 and d["outputs"] >= 4
    assert "resize.cpp" in d["last_error"]
    assert (f"teto track: error: {n_bad} output(s) failed in the estimator and are missing "
            f"(estimator:error {n_bad}; last: error: OpenCV(4.13) resize.cpp") in cap.err
    assert "faults in the event stream" not in cap.err
    assert cli_main(argv + ["--allow-partial"]) == 0
    assert "teto track: warning: " in capsys.readouterr().err
