"""The three real recordings (event_camera_codecs test data) read and decode to EXACTLY the
upstream expected results (shared/docs/event_formats.md), through `teto events stats`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from support import SHARED_DATA
from teto_ros import cli
from teto_ros.io.bags import open_bag

REAL = SHARED_DATA / "real_bags"

EXPECTED = {
    "test_data_evt3_trigger": {
        "messages": 105, "encoding": "evt3", "width": 1280, "height": 720,
        "sum_t_ns": 1222326831810000, "sum_x": 42078718, "sum_y": 31656267, "events_on": 41439,
        "sum_trigger_t_ns": 29096982000, "triggers_rising": 1, "sum_trigger_channel": 0,
    },
    "test_data_libcaer_rollover": {
        "messages": 201, "encoding": "libcaer", "width": 640, "height": 480,
        "sum_t_ns_mod_2_64": 15762826572202229126, "sum_x": 111651612, "sum_y": 82801007,
        "events_on": 181908,
    },
    "test_data_mono_cd": {
        "messages": 2, "encoding": "mono", "width": 640, "height": 480,
        "sum_t_ns": 4950000, "sum_x": 34450, "sum_y": 26450, "events_on": 50,
    },
}  # fmt: skip


def _bag(name: str) -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real bags not found at {REAL} (CI lays shared/ beside the repo clone)")
    return REAL / name


@pytest.mark.parametrize(
    "name, msgtype, count, start, duration, reliability",
    [
        ("test_data_evt3_trigger", "event_camera_msgs/msg/EventPacket", 105, 1691878988653097653,
         840424716, "reliable"),
        ("test_data_libcaer_rollover", "event_camera_msgs/msg/EventPacket", 201,
         1702309120772180428, 1990585667, "best_effort"),
        ("test_data_mono_cd", "event_array_msgs/msg/EventArray", 2, 1639872000000000000, 50000,
         None),
    ],
)  # fmt: skip
def test_real_bag_reading(name, msgtype, count, start, duration, reliability):
    """Old (v4/v5) sqlite3 bags without stored definitions: read with the default typestore."""
    bag = _bag(name)
    with open_bag(bag) as r:
        assert r.storage == "sqlite3"
        (t,) = r.topics
        assert (t.name, t.msgtype, t.count) == ("/event_camera/events", msgtype, count)
        assert t.is_event_topic
        assert (r.start_ns, r.duration_ns, r.end_ns) == (start, duration, start + duration)
        if reliability is None:
            assert t.qos_profiles == []
        else:
            assert t.qos_profiles[0]["reliability"] == reliability
        n = 0
        last = None
        enc = EXPECTED[name]["encoding"]
        for topic, mt, t_log, m in r.messages():
            assert topic == "/event_camera/events" and mt == msgtype
            assert last is None or t_log >= last
            last = t_log
            assert (m.encoding == enc and (m.width,
                                           m.height) == (EXPECTED[name]["width"],
                                                         EXPECTED[name]["height"]))
            assert m.events.dtype.name == "uint8" and m.events.size > 0
            n += 1
        assert n == count and last == start + duration
    # the .db3 file on its own opens too
    (db3,) = sorted(bag.glob("*.db3"))
    with open_bag(db3) as r:
        assert r.topics[0].count == count


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_events_stats_matches_upstream(name, capsys):
    bag = _bag(name)
    rc = cli.main(["events", "stats", str(bag), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    d = json.loads(out)
    for key, want in EXPECTED[name].items():
        assert d[key] == want, f"{name}: {key} = {d[key]!r}, expected {want!r}"
    assert d["sum_t_ns_mod_2_64"] == d["sum_t_ns"] % 2**64
    assert d["events"] == d["events_on"] + d["events_off"] > 0
    assert d["t_first_ns"] is not None and d["t_last_ns"] is not None
    assert d["lost_messages"] == 0
    assert d["topic"] == "/event_camera/events"
    for key in ("triggers_rising", "triggers_falling", "faults", "fault_count"):
        assert key in d
