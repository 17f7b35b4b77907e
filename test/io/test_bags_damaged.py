"""Damaged bags: every command reads what is readable, says what it skipped, and exits 3
(incomplete) unless ``--allow-partial`` (issue 10, items 3, 5 and 7)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml

from teto_ros import cli
from teto_ros.commands.partial import EXIT_INCOMPLETE
from teto_ros.events.codecs import Evt3Encoder
from teto_ros.events.types import make_events
from teto_ros.io import msgs
from teto_ros.io.bags import BagFormatError, BagWriter, open_bag

EV = "event_camera_msgs/msg/EventPacket"
TOPIC = "/event_camera/events"
T0 = 1_700_000_000_000_000_000
N_PER = 50  # events per packet


def _packets(n: int, seed: int = 0) -> list[bytes]:
    """``n`` evt3 packets of 1 ms, ``N_PER`` events each (exactly decodable)."""
    rng = np.random.default_rng(seed)
    m = n * N_PER
    t = np.sort(rng.integers(0, n * 1_000_000, m)) // 1000 * 1000
    ev = make_events(rng.integers(0, 64, m), rng.integers(0, 48, m), rng.integers(0, 2, m), t)
    enc = Evt3Encoder()
    return [enc.encode(ev[i * N_PER:(i + 1) * N_PER]) for i in range(n)]


def _write(path, n=100, bad_every=None):
    pk = _packets(n)
    with BagWriter(path) as w:
        w.add_topic(TOPIC, EV, qos="sensor")
        for i, p in enumerate(pk):
            t = T0 + i * 1_000_000
            if bad_every and i % bad_every == bad_every - 1:
                w.write(TOPIC, t, b"\x00\x01\x00\x00\xff\xff\xff\x7f")  # not an EventPacket
            else:
                w.write(TOPIC, t, msgs.event_packet(p, 64, 48, "evt3", seq=i, stamp_ns=t,
                                                    store=w.typestore))
    return path


def _run(argv, capsys):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_metadata_fields_that_are_not_lists_are_named(tmp_path):
    bag = _write(tmp_path / "b", n=3)
    meta_path = bag / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for key, bad in (("relative_file_paths", "b_0.mcap"), ("topics_with_message_count", 7)):
        m = json.loads(json.dumps(meta))
        m["rosbag2_bagfile_information"][key] = bad
        meta_path.write_text(yaml.safe_dump(m))
        with pytest.raises(BagFormatError, match=f"metadata.yaml: .*{key} must be a list, got "):
            open_bag(bag)


def test_bad_cdr_messages_are_skipped_and_counted(tmp_path, capsys):
    bag = _write(tmp_path / "b", n=100, bad_every=10)
    rc, out, err = _run(["events", "stats", str(bag), "--json"], capsys)
    d = json.loads(out)
    assert rc == EXIT_INCOMPLETE
    # the skipped ones are seq gaps: evt3 waits for fresh time words after each
    assert d["messages"] == 90 and d["lost_messages"] == 9  # the 100th (bad) is last
    assert 0.6 * 90 * N_PER < d["events"] < 90 * N_PER and d["faults"]["unsynced_words"] > 0
    assert d["read"]["skipped_messages"] == {TOPIC: 10}
    assert d["read"]["missing_messages"] == {} and not d["read"]["complete"]
    assert "skipped 10 message(s) that do not deserialise" in err and "--allow-partial" in err
    rc, out, err = _run(["events", "stats", str(bag), "--allow-partial"], capsys)
    assert rc == 0 and "warning: /event_camera/events: skipped 10" in err
    assert "Traceback" not in err
    # teto track skips and counts them too (it used to abort on the first)
    out_bag = tmp_path / "o.mcap"
    argv = ["track", str(bag), "--out", str(out_bag), "--json", "--no-progress"]
    rc, out, err = _run(argv, capsys)
    d = json.loads(out)
    assert rc == EXIT_INCOMPLETE and d["read"]["skipped_messages"] == {TOPIC: 10}
    assert d["outputs"] >= 2 and d["lost_messages"] == 9 and out_bag.is_file()
    assert "skipped 10 message(s) that do not deserialise" in err and "Traceback" not in err
    rc, out, err = _run(argv + ["--allow-partial"], capsys)
    assert rc == 0 and json.loads(out)["read"]["skipped_messages"] == {TOPIC: 10}


def test_complete_bag_has_a_complete_report(tmp_path, capsys):
    bag = _write(tmp_path / "b", n=20)
    rc, out, err = _run(["events", "stats", str(bag), "--json"], capsys)
    assert rc == 0 and err == ""
    assert json.loads(out)["read"] == {"complete": True, "truncated": False, "damage": [],
                                       "skipped_messages": {}, "skip_reasons": {},
                                       "missing_messages": {}}


def test_truncated_mcap_warns_and_exits_incomplete(tmp_path, capsys, repo_root):
    src = repo_root / "bags" / "sample"
    bag = tmp_path / "cut"
    bag.mkdir()
    shutil.copy(src / "metadata.yaml", bag)
    data = (src / "sample_0.mcap").read_bytes()
    with open_bag(src) as r:  # cut 1000 bytes into the second chunk
        first = r._sources[0]._reader.get_summary().chunk_indexes[1].chunk_start_offset
    (bag / "sample_0.mcap").write_bytes(data[:first + 1000])
    for argv in (["events", "stats", str(bag), "--json"], ["track", str(bag), "--out",
                 str(tmp_path / "o.mcap"), "--json", "--no-progress"]):
        rc, out, err = _run(argv, capsys)
        assert rc == EXIT_INCOMPLETE, err
        d = json.loads(out)
        rd = d["read"]
        assert rd["truncated"] and not rd["complete"]
        (dmg,) = rd["damage"]
        assert dmg["offset"] <= first + 1000
        assert dmg["bytes_unread"] == first + 1000 - dmg["offset"]
        missing = rd["missing_messages"]["/event_camera/events"]
        assert missing > 0
        assert "damaged or cut-off MCAP tail" in err and "listed in metadata.yaml" in err
    assert (tmp_path / "o.mcap").is_file()  # what was readable is tracked and written
    rc, out, err = _run(["events", "stats", str(bag), "--allow-partial"], capsys)
    assert rc == 0 and "warning:" in err
    rc, out, err = _run(["inspect", str(bag)], capsys)  # inspect describes: warns, exits 0
    assert rc == 0 and "warning:" in err
    # teto eval iei read the 345 readable messages and said nothing (exit 0)
    argv = ["eval", "iei", "--out", str(tmp_path / "iei"), "--real", str(bag), "--match", "none",
            "--size", "64x48", "--duration", "0.2", "--json"]
    rc, out, err = _run(argv, capsys)
    assert rc == EXIT_INCOMPLETE, err
    rd = json.loads(out)["read"][str(bag)]
    assert rd["truncated"] and rd["missing_messages"]["/event_camera/events"] == missing
    assert "teto eval iei: warning:" in err and "damaged or cut-off MCAP tail" in err
    assert json.loads((tmp_path / "iei" / "iei.json").read_text())["result"]["read"][str(bag)][
        "truncated"]
    rc, out, err = _run([*argv, "--allow-partial"], capsys)
    assert rc == 0 and "warning:" in err and "Traceback" not in err


def test_alternating_encoding_decodes_every_event(tmp_path, capsys):
    """Issue 10 item 7: evt3 alternating with libcaer_cmp every packet decoded 12 % of the
    events (evt3 state was thrown away at every switch); each encoding keeps its decoder."""
    pk = _packets(40)
    bag = tmp_path / "alt"
    from teto_ros.events.codecs import encode_libcaer_cmp

    with BagWriter(bag) as w:
        w.add_topic(TOPIC, EV, qos="sensor")
        ev = make_events([1, 2, 3], [1, 1, 1], [1, 0, 1], [0, 0, 0])
        for i, p in enumerate(pk):
            t = T0 + i * 1_000_000
            enc, pay = ("evt3", p) if i % 2 == 0 else ("libcaer_cmp", encode_libcaer_cmp(ev, 0))
            w.write(TOPIC, t, msgs.event_packet(pay, 64, 48, enc, seq=i, stamp_ns=t,
                                                store=w.typestore))
    rc, out, err = _run(["events", "stats", str(bag), "--json"], capsys)
    d = json.loads(out)
    assert rc == 0 and d["events"] == 20 * N_PER + 20 * 3  # every event of both encodings
    assert d["faults"]["reinit"] == 1 and d["faults"]["encoding_switch"] == 38
    assert "unsynced_words" not in d["faults"]
    assert "encoding_switch 38 (the stream switched back to an encoding" in err
