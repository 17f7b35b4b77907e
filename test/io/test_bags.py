"""Bag reading/writing: round trips (MCAP, sqlite3, ROS 1), ros2idl MCAP, odd metadata,
atomic writes and clear errors. ROS-free; small synthetic bags in tmp_path."""

from __future__ import annotations

import shutil
from io import BytesIO

import numpy as np
import pytest
import yaml

from teto_ros.contract.messages import cloud_to_records, image_to_array
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.events.types import make_events
from teto_ros.io import msgs
from teto_ros.io.bags import (
    BagError,
    BagFormatError,
    BagWriteError,
    BagWriter,
    UnknownTopicError,
    UnknownTypeError,
    open_bag,
    qos_profile,
)
from teto_ros.io.typestore import (
    TypeRegistrationError,
    get_typestore,
    is_event_msgtype,
    normalize_msgtype,
    register_definition,
)

EV = "event_camera_msgs/msg/EventPacket"
IMG = "sensor_msgs/msg/Image"
T0 = 1_700_000_000_000_000_000


def _payload(i: int) -> bytes:
    return bytes((np.arange(10 + i, dtype=np.uint8) * (i + 3)).tolist())


def _image(i: int) -> np.ndarray:
    return (np.arange(12, dtype=np.uint8).reshape(3, 4) + 10 * i).astype(np.uint8)


def _write_sample(path, storage="mcap", n=4):
    with BagWriter(path, storage=storage) as w:
        w.add_topic("/event_camera/events", EV, qos="sensor")
        w.add_topic("/camera/image", IMG, qos="reliable")
        st = w.typestore
        for i in range(n):
            t = T0 + i * 1_000_000
            w.write("/event_camera/events", t,
                    msgs.event_packet(_payload(i), 640, 480, "evt3", seq=i, stamp_ns=t,
                                      frame_id="cam", store=st))
            if i % 2 == 0:
                w.write("/camera/image", t + 500,
                        msgs.image(_image(i), stamp_ns=t + 500, frame_id="cam", store=st))
    return path


# ----------------------------------------------------------------------------- typestore


def test_typestore_names_and_registration():
    assert normalize_msgtype("dvs_msgs/EventArray") == "dvs_msgs/msg/EventArray"
    assert normalize_msgtype(EV) == EV
    with pytest.raises(TypeRegistrationError):
        normalize_msgtype("nope")
    assert is_event_msgtype("event_array_msgs/EventArray")
    assert is_event_msgtype("prophesee_event_msgs/msg/EventArray")
    assert not is_event_msgtype(IMG)
    st = get_typestore()
    for name in (EV, "event_array_msgs/msg/EventArray", "dvs_msgs/msg/Event",
                 "dvs_msgs/msg/EventArray",
                 "prophesee_event_msgs/msg/Event", "prophesee_event_msgs/msg/EventArray"):
        assert name in st.fielddefs, name
    # the type hash rosidl computes for the message package (ros2 bag checks it)
    assert st.hash_rihs01(
        EV) == "RIHS01_d6fa176260b1f37e5a40845305315e150a0f18191241eb64f407442aa29844aa"
    fields = [f[0] for f in st.fielddefs[EV][1]]
    assert fields == ["header", "height", "width", "seq", "time_base", "encoding", "is_bigendian",
                      "events"]
    # ROS 1 flavour: Header with seq, Event.ts is a time
    st1 = get_typestore(ros1=True)
    assert [f[0] for f in st1.fielddefs["std_msgs/msg/Header"][1]][0] == "seq"
    # a fresh store each call: registering into one leaves the next untouched
    assert register_definition(st, "teto_test_msgs/msg/Foo", "int32 a\nfloat64[] b\n")
    assert "teto_test_msgs/msg/Foo" not in get_typestore().fielddefs
    with pytest.raises(TypeRegistrationError):
        register_definition(st, "teto_test_msgs/msg/Bad", "int32 a b c\n%%%\n")
    with pytest.raises(TypeRegistrationError, match="unknown type"):
        register_definition(st, "teto_test_msgs/msg/Ref", "other_msgs/Missing m\n")


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_rosbag2_round_trip(tmp_path, storage):
    bag = _write_sample(tmp_path / "bag", storage)
    ext = "mcap" if storage == "mcap" else "db3"
    assert sorted(p.name for p in bag.iterdir()) == sorted(["metadata.yaml", f"bag_0.{ext}"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]  # no temp dirs left
    for target in (bag, bag / f"bag_0.{ext}"):  # the directory and the storage file itself
        with open_bag(target) as r:
            assert r.storage == storage
            assert [(t.name, t.msgtype, t.count) for t in r.topics] == [
                ("/event_camera/events", EV, 4),
                ("/camera/image", IMG, 2),
            ]
            ev_q = r.topic("/event_camera/events").qos_profiles[0]
            assert (ev_q["reliability"], ev_q["history"], ev_q["depth"], ev_q["durability"]) == (
                "best_effort", "keep_last", 1000, "volatile")
            assert r.topic("/camera/image").qos_profiles[0]["reliability"] == "reliable"
            assert r.start_ns == T0
            assert r.end_ns == T0 + 3_000_000
            assert r.duration_ns == 3_000_000
            assert r.message_count == 6
            got = list(r.messages())
            assert [(g[0], g[2]) for g in got] == [
                ("/event_camera/events", T0), ("/camera/image", T0 + 500),
                ("/event_camera/events", T0 + 1_000_000),
                ("/event_camera/events", T0 + 2_000_000), ("/camera/image", T0 + 2_000_500),
                ("/event_camera/events", T0 + 3_000_000),
            ]  # fmt: skip
            evs = [g[3] for g in got if g[0] == "/event_camera/events"]
            for i, m in enumerate(evs):
                assert m.seq == i and m.width == 640 and m.height == 480 and m.encoding == "evt3"
                assert m.events.dtype == np.uint8 and bytes(m.events) == _payload(i)
                assert stamp_to_ns(m.header.stamp) == T0 + i * 1_000_000
                assert m.header.frame_id == "cam"
                assert np.frombuffer(m.events[: len(m.events) // 2 * 2],
                                     "<u2").size == len(m.events) // 2
            imgs = [g[3] for g in got if g[0] == "/camera/image"]
            assert [img.encoding for img in imgs] == ["mono8", "mono8"]
            np.testing.assert_array_equal(image_to_array(imgs[1]), _image(2))
            # topic and time filters (start inclusive, stop exclusive)
            sel = list(r.messages(topics=["/camera/image"]))
            assert [s[2] for s in sel] == [T0 + 500, T0 + 2_000_500]
            sel = list(r.messages(start_ns=T0 + 1_000_000, stop_ns=T0 + 3_000_000))
            assert [s[2] for s in sel] == [T0 + 1_000_000, T0 + 2_000_000, T0 + 2_000_500]
            # raw bytes deserialise to the same message
            topic, msgtype, t, raw = next(r.raw_messages("/event_camera/events"))
            assert (isinstance(raw, (bytes, memoryview))
                    and bytes(r.deserialize(raw, msgtype).events) == _payload(0))


def test_written_mcap_metadata_is_what_rosbag2_expects(tmp_path):
    from mcap.reader import make_reader

    bag = _write_sample(tmp_path / "b", "mcap")
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 8 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["b_0.mcap"] and meta["message_count"] == 6
    assert meta["duration"]["nanoseconds"] == 3_000_000
    assert meta["starting_time"]["nanoseconds_since_epoch"] == T0
    tm = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    ev = tm["/event_camera/events"]
    assert ev["message_count"] == 4 and ev["topic_metadata"]["serialization_format"] == "cdr"
    assert ev["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    qos = ev["topic_metadata"]["offered_qos_profiles"]
    assert isinstance(qos, str)  # v8: a YAML string with integer enums
    (q,) = yaml.safe_load(qos)
    assert (q["history"], q["depth"], q["reliability"], q["durability"],
            q["liveliness"]) == (1, 1000, 2, 2, 1)
    with open(bag / "b_0.mcap", "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        s = schemas[EV]
        assert s.encoding == "ros2msg"
        text = s.data.decode()
        assert text.startswith("std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\n")
        assert ("uint8[] events" in text and "MSG: std_msgs/Header" in text
                and "MSG: builtin_interfaces/Time" in text)
        chans = {c.topic: c for c in summary.channels.values()}
        assert chans["/event_camera/events"].message_encoding == "cdr"
        (cq,) = yaml.safe_load(chans["/event_camera/events"].metadata["offered_qos_profiles"])
        assert cq["reliability"] == 2 and cq["depth"] == 1000
        assert summary.statistics.message_count == 6


def test_rosbags_anyreader_reads_our_bags(tmp_path):
    from rosbags.highlevel import AnyReader

    for storage in ("mcap", "sqlite3"):
        bag = _write_sample(tmp_path / storage, storage)
        with AnyReader([bag], default_typestore=get_typestore()) as r:
            conns = [c for c in r.connections if c.topic == "/event_camera/events"]
            got = [r.deserialize(raw, c.msgtype) for c, _t, raw in r.messages(connections=conns)]
        assert [m.seq for m in got] == [0, 1, 2, 3]
        assert bytes(got[3].events) == _payload(3)


def test_ros1_round_trip(tmp_path):
    path = tmp_path / "r1.bag"
    ev = make_events([1, 2, 3], [4, 5, 6], [1, 0, 1], [T0 + 10, T0 + 20, T0 + 1_000_000_030])
    with BagWriter(path, storage="rosbag1") as w:
        st = w.typestore
        w.add_topic("/events", EV)
        w.add_topic("/dvs/events", "dvs_msgs/EventArray")  # ROS 1 spelling accepted
        w.add_topic("/image", IMG)
        w.write("/events", T0, msgs.event_packet(_payload(2), 346, 260, "evt3", seq=7,
                                                 stamp_ns=T0, store=st))
        w.write("/dvs/events", T0 + 5, msgs.legacy_event_array(
            ev, 346, 260, stamp_ns=T0 + 5, store=st))
        w.write("/image", T0 + 9, msgs.image(_image(1), stamp_ns=T0 + 9, store=st))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r1.bag"]
    with open_bag(path) as r:
        assert r.storage == "rosbag1"
        assert [(t.name, t.msgtype, t.count) for t in r.topics] == [
            ("/events", EV, 1), ("/dvs/events", "dvs_msgs/msg/EventArray", 1), ("/image", IMG, 1)]
        assert [t.name for t in r.event_topics] == ["/events", "/dvs/events"]
        assert (r.start_ns, r.end_ns, r.duration_ns) == (T0, T0 + 9, 9)
        got = {topic: (t, m) for topic, _mt, t, m in r.messages()}
    t, m = got["/events"]
    assert t == T0 and m.seq == 7 and bytes(m.events) == _payload(2) and m.width == 346
    _, d = got["/dvs/events"]
    back = msgs.legacy_event_array_to_numpy(d)
    np.testing.assert_array_equal(back, ev)
    np.testing.assert_array_equal(image_to_array(got["/image"][1]), _image(1))
    # ROS 1 data converted to CDR (what a ROS 2 publisher needs), both ways
    ros2 = get_typestore()
    with open_bag(path) as r:
        cdr = {topic: (mt, bytes(d)) for topic, mt, _t, d in r.raw_messages(cdr=True)}
        native = {topic: bytes(d) for topic, _mt, _t, d in r.raw_messages()}
        assert bytes(r.typestore.ros1_to_cdr(native["/events"], EV)) == cdr["/events"][1]
    pk = ros2.deserialize_cdr(cdr["/events"][1], EV)
    assert pk.seq == 7 and bytes(pk.events) == _payload(2) and stamp_to_ns(pk.header.stamp) == T0
    np.testing.assert_array_equal(msgs.legacy_event_array_to_numpy(
        ros2.deserialize_cdr(cdr["/dvs/events"][1], cdr["/dvs/events"][0])), ev)
    # CDR bytes (e.g. from an rclpy raw subscription) written into a ROS 1 bag
    with BagWriter(tmp_path / "from_cdr.bag", storage="rosbag1") as w:
        w.add_topic("/events", EV)
        w.write("/events", T0, cdr["/events"][1])
    with open_bag(tmp_path / "from_cdr.bag") as r:
        (m,) = [m for *_x, m in r.messages()]
    assert m.seq == 7 and bytes(m.events) == _payload(2) and m.header.frame_id == ""


def test_legacy_event_array_in_mcap(tmp_path):
    ev = make_events([0, 639], [0, 479], [0, 1], [5, T0])
    with BagWriter(tmp_path / "b") as w:
        w.add_topic("/p", "prophesee_event_msgs/msg/EventArray")
        w.write("/p", 1, msgs.legacy_event_array(ev, 640, 480,
                                                 msgtype="prophesee_event_msgs/msg/EventArray",
                                                 store=w.typestore))
    with open_bag(tmp_path / "b") as r:
        (_, _, _, m), = list(r.messages())
    np.testing.assert_array_equal(msgs.legacy_event_array_to_numpy(m), ev)


# ----------------------------------------------------------------------------- odd bags

SEP = "=" * 80
IDL_SCHEMA = f"""\
{SEP}
IDL: teto_test_msgs/msg/Sample
// generated from rosidl_adapter/resource/msg.idl.em
// with input from teto_test_msgs/msg/Sample.msg

#include "std_msgs/msg/Header.idl"
#include "teto_test_msgs/msg/Point.idl"

module teto_test_msgs {{
  module msg {{
    @verbatim (language="comment", text=
      "A sample, as rosidl writes it.")
    struct Sample {{
      std_msgs::msg::Header header;

      uint32 count;

      double value;

      string label;

      sequence<uint8> blob;

      teto_test_msgs::msg::Point where;
    }};
  }};
}};

{SEP}
IDL: teto_test_msgs/msg/Point
// generated from rosidl_adapter/resource/msg.idl.em

module teto_test_msgs {{
  module msg {{
    struct Point {{
      float x;

      float y;
    }};
  }};
}};
"""


def _write_idl_mcap(path):
    """An MCAP as `ros2 bag record` may write it: a ros2idl schema (here for a custom type)."""
    from mcap.writer import Writer

    store = get_typestore()
    assert register_definition(store, "teto_test_msgs/msg/Sample", IDL_SCHEMA, "ros2idl")
    cls = store.types["teto_test_msgs/msg/Sample"]
    bio = BytesIO()
    w = Writer(bio)
    w.start(profile="ros2", library="test")
    sid = w.register_schema("teto_test_msgs/msg/Sample", "ros2idl", IDL_SCHEMA.encode())
    cid = w.register_channel("/sample", "cdr", sid, metadata={"offered_qos_profiles": ""})
    ev_def, _ = store.generate_msgdef(EV, ros_version=2)
    sid2 = w.register_schema(EV, "ros2msg", ev_def.encode())
    cid2 = w.register_channel("/event_camera/events", "cdr", sid2)
    for i in range(3):
        pt = store.types["teto_test_msgs/msg/Point"](x=float(i), y=-1.0)
        m = cls(header=msgs.header(100 + i, "f", store), count=i, value=i * 0.5, label=f"s{i}",
                blob=np.arange(i, dtype=np.uint8), where=pt)
        data = bytes(store.serialize_cdr(m, "teto_test_msgs/msg/Sample"))
        w.add_message(cid, log_time=100 + i, data=data, publish_time=100 + i)
        pk = msgs.event_packet(_payload(i), 64, 48, "evt3", seq=i, store=store)
        w.add_message(cid2, log_time=100 + i, data=bytes(store.serialize_cdr(pk, EV)),
                      publish_time=100 + i)
    w.finish()
    path.write_bytes(bio.getvalue())
    return path


def test_mcap_with_ros2idl_schema(tmp_path):
    path = _write_idl_mcap(tmp_path / "rec.mcap")
    with open_bag(path) as r:
        assert {t.name: t.count for t in r.topics} == {"/sample": 3, "/event_camera/events": 3}
        got = list(r.messages(topics="/sample"))
        assert [(m.count, m.value, m.label, m.blob.tolist(), m.where.x, m.header.stamp.nanosec)
                for *_x, m in got] == [
            (0, 0.0, "s0", [], 0.0, 100), (1, 0.5, "s1", [0], 1.0, 101),
            (2, 1.0, "s2", [0, 1], 2.0, 102)]
        evs = [m for *_x, m in r.messages(topics=["/event_camera/events"])]
        assert [bytes(m.events) for m in evs] == [_payload(i) for i in range(3)]


def test_empty_storage_identifier_and_missing_metadata(tmp_path):
    bag = _write_sample(tmp_path / "b", "mcap")
    meta_path = bag / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    meta["rosbag2_bagfile_information"]["storage_identifier"] = ""
    meta_path.write_text(yaml.safe_dump(meta))
    with open_bag(bag) as r:
        assert r.storage == "mcap" and r.message_count == 6
        assert [m.seq for t, _, _, m in r.messages()
                if t == "/event_camera/events"] == [0, 1, 2, 3]
    with open_bag(meta_path) as r:  # metadata.yaml given instead of its directory
        assert r.path == bag and r.message_count == 6
    meta_path.unlink()  # no metadata.yaml at all: the storage file is found by suffix
    with open_bag(bag) as r:
        assert r.message_count == 6


def test_split_bag_is_merged_in_time_order(tmp_path):
    """Two storage files in one directory (no metadata): messages merge by log time."""
    a, b = tmp_path / "a", tmp_path / "b"
    for path, offs in ((a, 0), (b, 1)):
        with BagWriter(path) as w:
            w.add_topic("/x", "std_msgs/msg/UInt32", qos="reliable")
            cls = w.typestore.types["std_msgs/msg/UInt32"]
            for i in range(3):
                w.write("/x", 10 * i + offs, cls(data=10 * i + offs))
    d = tmp_path / "split"
    d.mkdir()
    shutil.copy(a / "a_0.mcap", d / "split_0.mcap")
    shutil.copy(b / "b_0.mcap", d / "split_1.mcap")
    with open_bag(d) as r:
        assert r.topics[0].count == 6
        assert [m.data for *_x, m in r.messages()] == [0, 1, 10, 11, 20, 21]
        assert (r.start_ns, r.end_ns) == (0, 21)


# ----------------------------------------------------------------------------- atomic writes


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "rosbag1"])
def test_atomic_write_leaves_nothing_on_failure(tmp_path, storage):
    target = tmp_path / ("bag.bag" if storage == "rosbag1" else "bag")
    with pytest.raises(RuntimeError, match="boom"):
        with BagWriter(target, storage=storage) as w:
            w.add_topic("/e", EV)
            w.write("/e", 5, msgs.event_packet(b"\x00\x01", 4, 4, store=w.typestore))
            assert not target.exists()  # nothing at the target while writing
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    # a message that cannot be serialised: clear error naming the topic, nothing left behind
    with pytest.raises(BagWriteError, match="/e"):
        with BagWriter(target, storage=storage) as w:
            w.add_topic("/e", EV)
            w.write("/e", 5, object())
    assert list(tmp_path.iterdir()) == []


def test_writer_argument_errors(tmp_path):
    _write_sample(tmp_path / "b")
    with pytest.raises(BagWriteError, match="exists already"):
        BagWriter(tmp_path / "b")
    with pytest.raises(BagWriteError, match="storage"):
        BagWriter(tmp_path / "c", storage="zip")
    with BagWriter(tmp_path / "c") as w:
        with pytest.raises(BagWriteError, match="unknown message type"):
            w.add_topic("/u", "nope_msgs/msg/Nope")
        w.add_topic("/u", "nope_msgs/msg/Nope", msgdef="int8 a\n")
        with pytest.raises(BagWriteError, match="was not added"):
            w.write("/other", 1, b"")
        with pytest.raises(BagWriteError, match="unknown QoS preset"):
            w.add_topic("/v", EV, qos="fast")
        with pytest.raises(BagWriteError, match="integer"):
            w.write("/u", 1.5, w.typestore.types["nope_msgs/msg/Nope"](a=1))
        w.write("/u", 1, w.typestore.types["nope_msgs/msg/Nope"](a=-3))
    with open_bag(tmp_path / "c") as r:  # the custom definition travelled with the bag
        assert [m.a for *_x, m in r.messages()] == [-3]
    # overwrite=True replaces the old bag atomically
    with BagWriter(tmp_path / "b", overwrite=True) as w:
        w.add_topic("/only", "std_msgs/msg/UInt32")
    with open_bag(tmp_path / "b") as r:
        assert [t.name for t in r.topics] == ["/only"] and r.message_count == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "c"]
    # a writer dropped without close(): warned about, nothing left behind
    w = BagWriter(tmp_path / "dropped")
    w.add_topic("/x", "std_msgs/msg/UInt32")
    with pytest.warns(ResourceWarning, match="never closed"):
        del w
        import gc

        gc.collect()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "c"]


def test_qos_profile_presets():
    q = qos_profile("sensor")
    assert (q["reliability"], q["history"], q["depth"],
            q["durability"]) == ("best_effort", "keep_last", 1000, "volatile")
    q = qos_profile({"reliability": "best_effort", "depth": 5})
    assert (q["reliability"], q["depth"], q["history"]) == ("best_effort", 5, "keep_last")
    with pytest.raises(BagWriteError):
        qos_profile({"speed": 3})


# ----------------------------------------------------------------------------- read errors


def test_read_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        open_bag(tmp_path / "missing")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not a bag at all")
    with pytest.raises(BagFormatError, match="junk.mcap"):
        open_bag(junk)
    empty = tmp_path / "empty.db3"
    empty.write_bytes(b"")
    with pytest.raises(BagFormatError, match="empty"):
        open_bag(empty)
    bag = _write_sample(tmp_path / "good")
    data = (bag / "good_0.mcap").read_bytes()
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(data[:300])  # cut inside the only chunk: nothing readable
    with pytest.raises(BagFormatError, match="trunc.mcap"):
        open_bag(trunc)
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])  # the chunk survives, the summary is cut off
    with open_bag(half) as r:
        assert r.truncated and r.message_count == 6 and len(list(r.messages())) == 6
    db = _write_sample(tmp_path / "gooddb", "sqlite3") / "gooddb_0.db3"
    bad_db = tmp_path / "bad.db3"
    bad_db.write_bytes(db.read_bytes()[:100])
    with pytest.raises(BagFormatError, match="bad.db3"):
        open_bag(bad_db)
    bad_meta = tmp_path / "badmeta"
    bad_meta.mkdir()
    (bad_meta / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    with pytest.raises(BagFormatError, match="metadata"):
        open_bag(bad_meta)
    nothing = tmp_path / "nothing"
    nothing.mkdir()
    with pytest.raises(BagFormatError, match="not a rosbag2 directory"):
        open_bag(nothing)
    assert issubclass(BagFormatError, ValueError) and issubclass(UnknownTopicError, BagError)


def test_unknown_topic_and_type(tmp_path):
    bag = _write_sample(tmp_path / "b")
    with open_bag(bag) as r:
        with pytest.raises(UnknownTopicError, match=r"/nope.*/event_camera/events"):
            list(r.messages(topics=["/nope"]))
        with pytest.raises(UnknownTopicError, match="/nope"):
            r.topic("/nope")
    # a sqlite3 bag that stores no definitions of a type nobody knows
    with BagWriter(tmp_path / "c", storage="sqlite3") as w:
        w.add_topic("/u", "nope_msgs/msg/Nope", msgdef="int8 a\n")
        w.write("/u", 1, w.typestore.types["nope_msgs/msg/Nope"](a=1))
    import sqlite3

    con = sqlite3.connect(tmp_path / "c" / "c_0.db3")
    con.execute("DELETE FROM message_definitions")
    con.commit()
    con.close()
    with open_bag(tmp_path / "c") as r:
        assert r.topics[0].msgtype == "nope_msgs/msg/Nope"
        assert len(list(r.raw_messages())) == 1  # raw access still works
        with pytest.raises(UnknownTypeError, match="nope_msgs/msg/Nope"):
            list(r.messages())


# ----------------------------------------------------------------------------- message helpers


def test_image_helpers_round_trip_and_step_padding():
    for arr, enc in (
        (np.arange(6, dtype=np.uint8).reshape(2, 3), "mono8"),
        (np.arange(24, dtype=np.uint8).reshape(2, 4, 3), "rgb8"),
        (np.arange(6, dtype=np.uint16).reshape(2, 3) * 1000, "mono16"),
        (np.linspace(-1, 1, 12, dtype=np.float32).reshape(2, 3, 2), "32FC2"),
    ):
        m = msgs.image(arr, stamp_ns=1_500_000_000)
        assert (m.encoding == enc and m.step == arr.shape[1] * arr.itemsize * (
            arr.shape[2] if arr.ndim == 3 else 1))
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1, 500_000_000)
        np.testing.assert_array_equal(image_to_array(m), arr)
    with pytest.raises(ValueError, match="channel"):
        msgs.image(np.zeros((2, 3), np.uint8), encoding="bgr8")
    # padded rows (step > width * bytes)
    m = msgs.image(np.zeros((2, 3), np.uint8))
    m.step = 4
    m.data = np.array([1, 2, 3, 99, 4, 5, 6, 99], np.uint8)
    np.testing.assert_array_equal(image_to_array(m), [[1, 2, 3], [4, 5, 6]])


def test_pointcloud2_and_time_helpers():
    pts = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("id", "<u4")])
    pts["x"], pts["id"] = [1.5, -2, 3], [7, 8, 9]
    m = msgs.pointcloud2(pts, frame_id="map")
    assert [(f.name, f.offset, f.datatype) for f in m.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("id", 12, 6)]
    assert (m.point_step, m.row_step, m.width, m.height) == (16, 48, 3, 1)
    back = cloud_to_records(m)
    np.testing.assert_array_equal(back["x"], pts["x"])
    np.testing.assert_array_equal(back["id"], pts["id"])
    t = msgs.time_msg(-1)
    assert (t.sec, t.nanosec) == (-1, 999_999_999) and stamp_to_ns(t) == -1
    pk = msgs.event_packet(np.array([1, 2], dtype="<u2"), 10, 20, seq=3, time_base=9)
    assert (bytes(pk.events) == b"\x01\x00\x02\x00"
            and (pk.seq, pk.time_base, pk.is_bigendian) == (3, 9, False))
    with pytest.raises(ValueError, match="width"):
        msgs.event_packet(b"", -1, 2)


def test_zstd_mcap_round_trip(tmp_path):
    payload = bytes(20_000)  # compresses well
    sizes = {}
    for comp in (None, "zstd"):
        path = tmp_path / f"b_{comp}"
        with BagWriter(path, compression=comp) as w:
            w.add_topic("/e", EV)
            for i in range(5):
                w.write("/e", i, msgs.event_packet(payload, 8, 8, seq=i, store=w.typestore))
        sizes[comp] = (path / f"{path.name}_0.mcap").stat().st_size
        with open_bag(path) as r:
            got = [m for *_x, m in r.messages()]
        assert ([m.seq for m in got] == list(range(5))
                and all(bytes(m.events) == payload for m in got))
    assert sizes["zstd"] < sizes[None] // 10
    with pytest.raises(BagWriteError, match="only supported"):
        BagWriter(tmp_path / "x", storage="sqlite3", compression="zstd")


def test_mcap_without_summary_or_chunks(tmp_path):
    """An interrupted recording (summary/footer missing, tail
    cut) and an unchunked MCAP read in order."""
    from mcap.writer import Writer

    store = get_typestore()
    cls = store.types["std_msgs/msg/UInt32"]
    msgdef, _ = store.generate_msgdef("std_msgs/msg/UInt32", ros_version=2)

    def make(**kwargs):
        bio = BytesIO()
        w = Writer(bio, **kwargs)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/UInt32", "ros2msg", msgdef.encode())
        cid = w.register_channel("/n", "cdr", sid)
        offsets = []
        for i in range(5):
            w.add_message(cid, log_time=50 + i,
                          data=bytes(store.serialize_cdr(cls(data=i), "std_msgs/msg/UInt32")),
                          publish_time=0)
            offsets.append(bio.tell())
        w.finish()
        return bio.getvalue(), offsets

    data, _ = make(use_chunking=False)
    (tmp_path / "unchunked.mcap").write_bytes(data)
    with open_bag(tmp_path / "unchunked.mcap") as r:
        assert not r.truncated
        assert r.topics[0].count == 5 and (r.start_ns, r.end_ns) == (50, 54)
        assert [m.data for *_x, m in r.messages()] == [0, 1, 2, 3, 4]
    # unchunked, cut in the middle of the 5th message record: the first 4 are read
    data, offsets = make(use_chunking=False)
    (tmp_path / "cut.mcap").write_bytes(data[: offsets[3] + 7])
    with open_bag(tmp_path / "cut.mcap") as r:
        assert r.truncated
        assert r.topics[0].count == 4 and (r.start_ns, r.end_ns) == (50, 53)
        assert [m.data for *_x, m in r.messages()] == [0, 1, 2, 3]


def test_unknown_type_from_ament_index(tmp_path, monkeypatch):
    """On a ROS install the writer finds a custom type's .msg files (and the types they use)."""
    share = tmp_path / "prefix" / "share"
    (share / "my_msgs" / "msg").mkdir(parents=True)
    (share / "my_msgs" / "msg" / "Track.msg").write_text("std_msgs/Header "
                                                         "header\nmy_msgs/Point2[] points\nuint32 "
                                                         "id\n")
    (share / "my_msgs" / "msg" / "Point2.msg").write_text("float32 x\nfloat32 y\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "nowhere") + ":"
                       + str(tmp_path / "prefix"))
    with BagWriter(tmp_path / "b") as w:
        w.add_topic("/tracks", "my_msgs/msg/Track", qos="reliable")
        T, P = w.typestore.types["my_msgs/msg/Track"], w.typestore.types["my_msgs/msg/Point2"]
        w.write("/tracks", 3, T(header=msgs.header(3, store=w.typestore),
                                points=[P(x=1.5, y=-2.0)], id=9))
        with pytest.raises(BagWriteError, match="ament index"):
            w.add_topic("/x", "other_msgs/msg/Nothing")
    with open_bag(tmp_path / "b") as r:  # the definition travelled with the bag
        (m,) = [m for *_x, m in r.messages()]
    assert m.id == 9 and (m.points[0].x, m.points[0].y) == (1.5, -2.0)


def _ros_or_skip():
    try:
        from event_camera_msgs.msg import EventPacket
        from rclpy.serialization import deserialize_message, serialize_message
        from sensor_msgs.msg import Image
    except Exception as exc:  # no ROS environment (source install/teto_env.sh)
        pytest.skip(f"rclpy / event_camera_msgs not importable: {exc}")
    return EventPacket, Image, serialize_message, deserialize_message


def test_bytes_interoperate_with_rclpy(tmp_path):
    """Our CDR is byte-identical to rclpy's; a bag recorded from rclpy raw bytes reads back."""
    EventPacket, Image, serialize_message, deserialize_message = _ros_or_skip()
    m = EventPacket()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 5, 7, "cam"
    m.width, m.height, m.seq, m.time_base, m.encoding = 640, 480, 3, 11, "evt3"
    m.events = bytes(range(7))
    raw = serialize_message(m)
    st = get_typestore()
    ours = msgs.event_packet(bytes(range(7)), 640, 480, "evt3", seq=3, time_base=11,
                             stamp_ns=5_000_000_007, frame_id="cam", store=st)
    ours_raw = bytes(st.serialize_cdr(ours, EV))
    # byte-identical except the alignment padding, which Fast CDR (rclpy) leaves uninitialised
    # and rosbags zeroes: CDR header 4 + stamp 8 + frame_id (4 + 4) + h, w 8 + seq, time_base 16
    # + encoding (4 + 5) + is_bigendian 1 = 54, then 2 bytes of padding before the uint8[] length
    assert len(ours_raw) == len(raw) == 56 + 4 + 7
    padding = {54, 55}
    assert [i for i in range(len(raw)) if ours_raw[i] != raw[i] and i not in padding] == []
    assert ours_raw[54:56] == b"\0\0"
    with BagWriter(tmp_path / "rec") as w:
        # what the recorder node does with raw=True subscriptions
        w.add_topic("/e", EV)
        w.add_topic("/i", IMG, qos="reliable")
        w.write("/e", 1, raw)
        w.write("/i", 2, msgs.image(_image(3), stamp_ns=2, store=w.typestore))
    with open_bag(tmp_path / "rec") as r:
        got = {t: d for t, _mt, _tl, d in r.raw_messages()}
    back = deserialize_message(bytes(got["/e"]), EventPacket)
    assert (back.seq, back.time_base, back.width,
            bytes(back.events)) == (3, 11, 640, bytes(range(7)))
    img = deserialize_message(bytes(got["/i"]), Image)
    assert (img.encoding, img.width, img.height,
            bytes(img.data)) == ("mono8", 4, 3, _image(3).tobytes())


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "rosbag1"])
def test_interleaved_streams_of_one_reader(tmp_path, storage):
    """Two message streams of one open bag consumed in lock step (several MCAP chunks)."""
    path = tmp_path / ("b.bag" if storage == "rosbag1" else "b")
    with BagWriter(path, storage=storage) as w:
        w.add_topic("/a", EV)
        w.add_topic("/b", EV)
        for i in range(700):
            w.write("/a", 2 * i, msgs.event_packet(bytes(1024), 1, 1, seq=i, store=w.typestore))
            w.write("/b", 2 * i + 1, msgs.event_packet(bytes(1024), 1, 1, seq=10_000 + i,
                                                       store=w.typestore))
    with open_bag(path) as r:
        pairs = list(zip(r.messages("/a"), r.messages("/b")))
    assert [(a[3].seq, b[3].seq) for a, b in pairs] == [(i, 10_000 + i) for i in range(700)]
