"""StreamDecoder: seq gaps, resync, re-initialisation, fault counting, strict mode;
TimeSync; legacy arrays (objects and raw CDR / ROS 1 bytes)."""

import array
from dataclasses import dataclass, field

import numpy as np
import pytest

from teto_ros.events.codecs import (DecodeError, StreamDecoder, encode_evt3,
                                    legacy_events_from_msg, parse_legacy_cdr, parse_legacy_ros1)
from teto_ros.events.timesync import TimeSync, TimeSyncError
from teto_ros.events.types import make_events


# every test here runs on both decoder backends (fixture in conftest.py)
pytestmark = pytest.mark.usefixtures("decode_backend")


@dataclass
class Stamp:
    sec: int = 0
    nanosec: int = 0


@dataclass
class Header:
    stamp: Stamp = field(default_factory=Stamp)
    frame_id: str = ""


@dataclass
class Packet:
    events: object
    seq: int = 0
    encoding: str = "evt3"
    width: int = 640
    height: int = 480
    time_base: int = 0
    header: Header = field(default_factory=Header)
    is_bigendian: bool = False


def w(*ws) -> bytes:
    return np.array(ws, "<u2").tobytes()


def pkt(events, seq, stamp_ns=10**18, **kw):
    return Packet(events=events, seq=seq, header=Header(
        Stamp(stamp_ns // 10**9, stamp_ns % 10**9)), **kw)


def test_seq_gap_counts_and_resyncs_evt3():
    sd = StreamDecoder()
    assert sd.decode_message(pkt(w(0x8001, 0x6002, 0x0003, 0x2004), 10)).events.shape == (1,)
    out = sd.decode_message(pkt(w(0x2005), 11))           # state carries over: same y and time
    assert out.events.tolist() == [(5, 3, 0, ((1 << 12) + 2) * 1000)]
    out = sd.decode_message(pkt(w(0x2006, 0x8001, 0x2007, 0x6003, 0x2008), 14))
    assert sd.lost_messages == 2 and out.faults["lost_messages"] == 2
    assert out.events["x"].tolist() == [8]                # dropped until TIME_HIGH + TIME_LOW
    assert out.faults["unsynced_words"] == 2
    assert sd.faults["lost_messages"] == 2


def test_seq_going_back_reinitialises():
    sd = StreamDecoder()
    sd.decode_message(pkt(w(0x8001, 0x6002, 0x0003, 0x2004), 5))
    out = sd.decode_message(pkt(w(0x2005), 1))
    assert out.faults["seq_reset"] == 1 and out.events.shape == (0,)   # fresh decoder: unsynced


def test_geometry_and_encoding_change_reinitialise():
    sd = StreamDecoder()
    sd.decode_message(pkt(w(0x8001, 0x6002, 0x0003), 1))
    out = sd.decode_message(pkt(w(0x2004), 2, width=320, height=240))
    assert out.faults["reinit"] == 1 and out.events.shape == (0,)
    q = np.array([(3 << 48) | (2 << 32) | 7], "<u8").tobytes()
    out = sd.decode_message(pkt(q, 3, encoding="mono", time_base=100))
    assert out.faults["reinit"] == 1 and out.events.tolist() == [(2, 3, 0, 107)]
    assert sd.encoding == "mono"


@pytest.mark.parametrize("conv", [bytes, bytearray, lambda b: np.frombuffer(b, np.uint8),
                                  lambda b: array.array("B", b), lambda b: list(b)])
def test_payload_buffer_kinds(conv):
    raw = w(0x8000, 0x6001, 0x0002, 0x2003)
    out = StreamDecoder().decode_message(pkt(conv(raw), 0))
    assert out.events.tolist() == [(3, 2, 0, 1000)]


def test_faults_counted_never_raised():
    sd = StreamDecoder()
    msgs = [
        pkt(b"", 0),                                         # empty
        pkt(w(0x8000, 0x6000), 1, encoding="evt9"),          # unknown encoding
        pkt(w(0x8000, 0x6000), 2, width=0),                  # zero geometry
        pkt(w(0x8000, 0x6000, 0x9999, 0x0001, 0x27FF) + b"\x01", 3),   # garbage, oob, odd
        object(),                                            # not a message at all
    ]
    outs = [sd.decode_message(m) for m in msgs]
    assert outs[0].faults["empty_message"] == 1
    assert outs[1].faults["unknown_encoding"] == 1
    assert outs[2].faults["bad_geometry"] == 1
    # (message 3 returns to message 0's evt3 640x480: its decoder continues, encoding_switch)
    assert outs[3].faults == {"reserved_words": 1, "out_of_bounds": 1,
                              "odd_byte_count": 1, "encoding_switch": 1}
    assert outs[4].faults["bad_message"] == 1
    assert all(o.events.shape == (0,) for o in outs)
    assert sd.faults["unknown_encoding"] == 1 and sd.messages == 5


def test_strict_raises_with_encoding_seq_offset():
    sd = StreamDecoder(strict=True)
    with pytest.raises(DecodeError,
                       match=r"reserved words.*encoding='evt3', seq=7, byte offset 6"):
        sd.decode_message(pkt(w(0x8000, 0x6000, 0x0001, 0x9999), 7))
    with pytest.raises(DecodeError, match=r"odd byte count.*byte offset 4"):
        StreamDecoder(strict=True).decode_message(pkt(w(0x8000, 0x6000) + b"\x00", 1))
    with pytest.raises(DecodeError, match=r"unknown encoding.*'evt9'.*seq=2"):
        StreamDecoder(strict=True).decode_message(pkt(b"\x00\x00", 2, encoding="evt9"))
    rec = np.zeros(2, np.dtype([("d", "<u4"), ("ts", "<i4")]))
    rec["d"] = [1 | (1 << 17), 0]
    with pytest.raises(DecodeError, match=r"invalid events.*'libcaer'.*byte offset 8"):
        StreamDecoder(strict=True).decode_message(pkt(rec.tobytes(), 3, encoding="libcaer"))


def test_timesync_fed_by_stream_decoder():
    ev = make_events([1, 2], [1, 1], [1, 0], [5_000_000, 6_000_000])
    sd = StreamDecoder()
    sd.decode_message(pkt(encode_evt3(ev), 0, stamp_ns=2_000_000_000))
    assert sd.timesync.offset_ns == 2_000_000_000 - 5_000_000
    assert sd.to_ros(6_000_000) == 2_001_000_000


def test_timesync_ema_and_reset():
    ts = TimeSync(alpha=0.5)
    with pytest.raises(TimeSyncError):
        ts.to_ros(0)
    assert ts.update(1000, 100) == 900
    assert ts.update(2000, 1000) == 950          # 900 + 0.5 * (1000 - 900)
    assert ts.update(3000, 2000) == 975
    assert ts.to_ros(np.array([0, 25])).tolist() == [975, 1000]
    assert ts.to_sensor(1975) == 1000
    assert ts.last_sensor_time_ns == 2000 and ts.last_stamp_ns == 3000
    ts.update(500, 0)                            # header time went backwards: restart
    assert ts.offset_ns == 500 and ts.resets == 1 and ts.samples == 1
    # large absolute times keep ns resolution
    big = TimeSync()
    big.update(1_700_000_000_123_456_789, 1)
    big.update(1_700_000_000_223_456_789, 100_000_001)
    assert big.offset_ns == 1_700_000_000_123_456_788
    with pytest.raises(ValueError):
        TimeSync(alpha=0)


# ------------------------------------------------------------------------ legacy arrays
def _legacy_store(ros1: bool):
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    tdef = "time" if ros1 else "builtin_interfaces/Time"
    types = {}
    for pkg in ("dvs_msgs", "prophesee_event_msgs"):
        types.update(get_types_from_msg(f"uint16 x\nuint16 y\n{tdef} ts\nbool polarity\n",
                                        f"{pkg}/msg/Event"))
        types.update(get_types_from_msg(
            f"std_msgs/Header header\nuint32 height\nuint32 width\n{pkg}/Event[] events\n",
            f"{pkg}/msg/EventArray"))
    ts.register(types)
    return ts


@pytest.mark.parametrize("ros1", [False, True])
@pytest.mark.parametrize("pkg", ["dvs_msgs", "prophesee_event_msgs"])
def test_legacy_raw_fast_path_matches_objects(ros1, pkg):
    ts = _legacy_store(ros1)
    E, A = ts.types[f"{pkg}/msg/Event"], ts.types[f"{pkg}/msg/EventArray"]
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    for fid in ("", "a", "cam", "frame"):
        for n in (0, 1, 2, 7):
            evs = [E(x=i + 1, y=2 * i + 3, ts=T(sec=100 + i, nanosec=1000 * i + 7),
                     polarity=bool(i % 2))
                   for i in range(n)]
            hk = dict(stamp=T(sec=5, nanosec=6), frame_id=fid)
            if ros1:
                hk["seq"] = 3
            m = A(header=H(**hk), height=480, width=640, events=evs)
            raw = (ts.serialize_ros1 if ros1 else ts.serialize_cdr)(m, f"{pkg}/msg/EventArray")
            la = (parse_legacy_ros1 if ros1 else parse_legacy_cdr)(raw)
            obj = legacy_events_from_msg(m)
            assert np.array_equal(la.events, obj)
            assert (la.width, la.height, la.frame_id,
                    la.stamp_ns) == (640, 480, fid, 5_000_000_006)
            if n:
                assert obj["t"][0] == 100 * 10**9 + 7 and obj["x"][-1] == n
    sd = StreamDecoder()
    out = sd.decode_message(m)          # legacy object through the StreamDecoder
    assert np.array_equal(out.events, obj) and sd.encoding == "legacy"
    out = sd.decode_legacy_raw(raw, "ros1" if ros1 else "cdr")
    assert np.array_equal(out.events, obj)


def test_legacy_truncated_raw():
    ts = _legacy_store(False)
    E, A = ts.types["dvs_msgs/msg/Event"], ts.types["dvs_msgs/msg/EventArray"]
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    m = A(header=H(stamp=T(sec=1, nanosec=2), frame_id="x"), height=4, width=4,
          events=[E(x=9, y=1, ts=T(sec=1, nanosec=0), polarity=True)] * 3)
    raw = ts.serialize_cdr(m, "dvs_msgs/msg/EventArray")
    with pytest.raises(DecodeError, match="3 events need"):
        parse_legacy_cdr(raw[:-2])
    sd = StreamDecoder()
    out = sd.decode_legacy_raw(raw[:-2])
    assert out.faults["bad_message"] == 1
    out = sd.decode_legacy_raw(raw)                  # x = 9 >= width 4
    assert out.faults["out_of_bounds"] == 3 and out.events.shape == (0,)


def test_fuzz_never_raises_and_counts():
    rng = np.random.default_rng(42)
    sd = StreamDecoder()
    encs = ["evt3", "libcaer_cmp", "libcaer", "mono", "trigger", "evt2", ""]
    for i in range(300):
        n = 0 if i % 25 == 0 else int(rng.integers(0, 400))
        raw = rng.integers(0, 256, n).astype(np.uint8)
        m = pkt(raw, int(rng.integers(0, 50)), encoding=str(rng.choice(encs)),
                width=int(rng.choice([0, 1, 640, 5000])), height=int(rng.choice([0, 1, 480])),
                time_base=int(rng.integers(0, 1 << 62)))
        out = sd.decode_message(m)
        assert out.events.dtype.names == ("x", "y", "polarity", "t")
        if out.events.shape[0] and m.width > 0 and m.encoding in ("evt3", "libcaer_cmp"):
            assert out.events["x"].max() < m.width and out.events["y"].max() < m.height
    assert sd.messages == 300
    assert sd.faults["unknown_encoding"] > 0 and sd.faults["bad_geometry"] > 0
    assert sd.faults["odd_byte_count"] > 0 and sd.faults["empty_message"] > 0


def test_legacy_time_backwards_counted_and_kept():
    ts = _legacy_store(False)
    E, A = ts.types["dvs_msgs/msg/Event"], ts.types["dvs_msgs/msg/EventArray"]
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    evs = [E(x=1, y=1, ts=T(sec=2, nanosec=0), polarity=True),
           E(x=2, y=1, ts=T(sec=1, nanosec=0), polarity=False)]
    m = A(header=H(stamp=T(sec=3, nanosec=0), frame_id=""), height=4, width=4, events=evs)
    out = StreamDecoder().decode_message(m)
    assert out.faults["time_backwards"] == 1 and out.events["t"].tolist() == [2 * 10**9, 10**9]
