"""`teto inspect` and `teto events stats` on small synthetic bags: numbers and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from teto_ros import cli
from teto_ros.events.types import make_events
from teto_ros.io import msgs
from teto_ros.io.bags import BagWriter

EV = "event_camera_msgs/msg/EventPacket"
T0 = 1_650_000_000_000_000_000
W, H = 64, 48


def _events(n=300, seed=1):
    rng = np.random.default_rng(seed)
    t = 1_000_000 + np.sort(rng.integers(0, 20_000, n)) * 1000  # µs resolution, in ns
    return make_events(rng.integers(0, W, n), rng.integers(0, H, n), rng.integers(0, 2, n), t)


def _evt3_bag(path, events, seqs=(0, 1, 3), extra_event_topic=False, storage="mcap"):
    from teto_ros.events.evt3 import Evt3Encoder

    packets = Evt3Encoder().encode_packets(events, events_per_packet=100)
    assert len(packets) == len(seqs)
    with BagWriter(path, storage=storage) as w:
        st = w.typestore
        w.add_topic("/event_camera/events", EV, qos="sensor")
        w.add_topic("/camera/image", "sensor_msgs/msg/Image", qos="reliable")
        if extra_event_topic:
            w.add_topic("/other/events", EV, qos="sensor")
        for i, (seq, p) in enumerate(zip(seqs, packets)):
            t = T0 + i * 10_000_000
            w.write("/event_camera/events", t,
                    msgs.event_packet(p, W, H, "evt3", seq=seq, stamp_ns=t, store=st))
            if extra_event_topic:
                w.write("/other/events", t, msgs.event_packet(
                    p, W, H, "evt3", seq=seq, stamp_ns=t, store=st))
        w.write("/camera/image", T0 + 5, msgs.image(np.zeros((H, W), np.uint8), stamp_ns=T0 + 5,
                                                    store=st))
    return path


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_inspect_json_without_decoding(tmp_path, capsys):
    bag = _evt3_bag(tmp_path / "b", _events())
    rc, out, err = _run(["inspect", str(bag), "--json", "--no-decode"], capsys)
    assert rc == 0, err
    d = json.loads(out)
    assert d["storage"] == "mcap" and d["messages"] == 4
    assert (d["start_ns"], d["end_ns"], d["duration_ns"]) == (T0, T0 + 20_000_000, 20_000_000)
    topics = {t["name"]: t for t in d["topics"]}
    ev = topics["/event_camera/events"]
    assert (ev["msgtype"], ev["count"], ev["is_event_topic"]) == (EV, 3, True)
    assert ev["rate_hz"] == pytest.approx(2 / 0.02)
    assert (ev["qos_profiles"][0]["reliability"] == "best_effort"
            and ev["qos_profiles"][0]["depth"] == 1000)
    e = ev["events"]
    assert (e["encoding"], e["width"], e["height"]) == ("evt3", W, H)
    assert e["lost_messages"] == 1  # seq 0, 1, 3
    img = topics["/camera/image"]
    assert img["count"] == 1 and not img["is_event_topic"] and "events" not in img


def test_inspect_human_readable(tmp_path, capsys):
    bag = _evt3_bag(tmp_path / "b", _events(), storage="sqlite3")
    rc, out, err = _run(["inspect", str(bag), "--no-decode"], capsys)
    assert rc == 0, err
    assert "Storage:   sqlite3  (" in out
    assert "/event_camera/events  [event_camera_msgs/msg/EventPacket]  3 msgs" in out
    assert "best_effort, keep_last(1000), volatile" in out
    assert "encoding evt3, geometry 64x48, lost messages 1" in out
    assert "Duration:  0.020000 s" in out


def test_events_stats_known_answer(tmp_path, capsys):
    ev = _events()
    bag = _evt3_bag(tmp_path / "b", ev, seqs=(0, 1, 2))
    rc, out, err = _run(["events", "stats", str(bag), "--json"], capsys)
    assert rc == 0, err
    d = json.loads(out)
    assert d["messages"] == 3 and d["encoding"] == "evt3" and (d["width"], d["height"]) == (W, H)
    assert (d["events_on"] == int(ev["polarity"].sum())
            and d["events_off"] == int((ev["polarity"] == 0).sum()))
    assert (d["sum_x"] == int(ev["x"].astype(np.int64).sum())
            and d["sum_y"] == int(ev["y"].astype(np.int64).sum()))
    # evt3 carries sensor time in µs: our times are whole µs, so the sums are exact
    assert d["sum_t_ns"] == sum(int(t) for t in ev["t"])
    assert d["sum_t_ns_mod_2_64"] == d["sum_t_ns"] % 2**64
    assert (d["t_first_ns"], d["t_last_ns"]) == (int(ev["t"][0]), int(ev["t"][-1]))
    assert d["lost_messages"] == 0 and d["triggers_rising"] == 0 and d["triggers_falling"] == 0
    # inspect (decoding) reports the same event count and rate
    rc, out, err = _run(["inspect", str(bag), "--json"], capsys)
    e = {t["name"]: t for t in json.loads(out)["topics"]}["/event_camera/events"]["events"]
    assert e["events"] == len(ev)
    span = (int(ev["t"][-1]) - int(ev["t"][0])) * 1e-9
    assert e["event_rate_hz"] == pytest.approx(len(ev) / span)


def test_exact_sum_has_no_overflow():
    from teto_ros.commands.events import _exact_sum_i64

    a = np.array([2**62, 2**62, 2**62, -5, 7], dtype=np.int64)
    assert _exact_sum_i64(a) == 3 * 2**62 + 2
    a = np.array([-(2**63), -1], dtype=np.int64)
    assert _exact_sum_i64(a) == -(2**63) - 1
    assert _exact_sum_i64(np.zeros(0, np.int64)) == 0


def test_cli_errors_are_one_line(tmp_path, capsys):
    rc, out, err = _run(["inspect", str(tmp_path / "missing")], capsys)
    assert rc == 1 and "bag not found" in err and err.count("\n") == 1
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    rc, out, err = _run(["events", "stats", str(junk), "--json"], capsys)
    assert rc == 1 and "junk.mcap" in err and err.count("\n") == 1
    bag = _evt3_bag(tmp_path / "two", _events(), extra_event_topic=True)
    rc, out, err = _run(["events", "stats", str(bag)], capsys)
    assert (rc == 1 and "several event topics" in err and "/other/events" in err
            and "/event_camera/events" in err)
    rc, out, err = _run(["events", "stats", str(bag), "--topic", "/nope"], capsys)
    assert rc == 1 and "no topic '/nope'" in err
    rc, out, err = _run(["events", "stats", str(bag), "--topic", "/camera/image"], capsys)
    assert rc == 1 and "not an event message type" in err
    # a bag without event topics
    with BagWriter(tmp_path / "noev") as w:
        w.add_topic("/x", "std_msgs/msg/UInt32")
    rc, out, err = _run(["events", "stats", str(tmp_path / "noev")], capsys)
    assert rc == 1 and "no event topic" in err


def test_events_stats_legacy_dvs_in_ros1_bag(tmp_path, capsys):
    ev = make_events([1, 2, 3], [4, 5, 6], [1, 0, 1], [10, 20, 1_000_000_030])
    with BagWriter(tmp_path / "r1.bag", storage="rosbag1") as w:
        w.add_topic("/dvs/events", "dvs_msgs/EventArray")
        for i in range(3):
            w.write("/dvs/events", 100 + i, msgs.legacy_event_array(
                ev, 346, 260, stamp_ns=100 + i, store=w.typestore))
    rc, out, err = _run(["events", "stats", str(tmp_path / "r1.bag"), "--json"], capsys)
    assert rc == 0, err
    d = json.loads(out)
    assert (d["messages"], d["width"], d["height"],
            d["msgtype"]) == (3, 346, 260, "dvs_msgs/msg/EventArray")
    assert (d["events_on"], d["events_off"], d["sum_x"], d["sum_y"]) == (6, 3, 18, 45)
    assert d["sum_t_ns"] == 3 * (10 + 20 + 1_000_000_030)
    assert (d["t_first_ns"], d["t_last_ns"]) == (10, 1_000_000_030)
    # each message replays the same 1 s: the active span is 3 s (the steps back are the two
    # time jumps), so 3 ev/s
    assert d["time_jumps"] == 2 and d["event_span_ns"] == 3 * (1_000_000_030 - 10)
    rc, out, err = _run(["events", "stats", str(tmp_path / "r1.bag")], capsys)
    assert rc == 0 and "events:    9  (ON 6, OFF 3)" in out and "event rate: 3.0 ev/s" in out
