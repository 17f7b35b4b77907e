"""The tracker's raw EventPacket intake: the CDR parser against rclpy's serialiser (hand-made
messages and the real bags' messages, field by field), hand-computed layouts (XCDR1 and XCDR2,
both byte orders), bad bytes, stamp patching, and the node with raw intake off."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from support import SHARED_DATA
from teto_ros.contract.cdr import image_cdr, patch_stamp_cdr, stamp_from_cdr
from teto_ros.contract.errors import CdrError
from teto_ros.contract.event_packet import parse_event_packet_cdr
from teto_ros.contract.messages import (
    flow_fields,
    image_fields,
    make_image,
    mask_fields,
)
from teto_ros.contract.topics import EVENT_PACKET_TYPE
from teto_ros.nodes.rclpy_factory import RclpyFactory

DATA = SHARED_DATA / "real_bags"


def _fields(m) -> tuple:
    return (int(m.header.stamp.sec), int(m.header.stamp.nanosec), str(m.header.frame_id),
            int(m.height),
            int(m.width), int(m.seq), int(m.time_base), str(m.encoding), bool(m.is_bigendian),
            bytes(np.asarray(m.events, np.uint8).tobytes()))


def _hand_cdr(order: str, align8: int, sec, nsec, frame_id: bytes, h, w, seq, tb, enc: bytes,
              big: bool,
              payload: bytes) -> bytes:
    """EventPacket serialised by hand (independent of the parser's code)."""
    kind = {("<", 8): 1, ("<", 4): 7, (">", 8): 0, (">", 4): 6}[(order, align8)]
    body = bytearray()

    def pad(a):
        while len(body) % a:
            body.append(0)

    body += struct.pack(order + "iI", sec, nsec)
    body += struct.pack(order + "I", len(frame_id) + 1) + frame_id + b"\0"
    pad(4)
    body += struct.pack(order + "II", h, w)
    pad(align8)
    body += struct.pack(order + "QQ", seq, tb)
    body += struct.pack(order + "I", len(enc) + 1) + enc + b"\0"
    body.append(1 if big else 0)
    pad(4)
    body += struct.pack(order + "I", len(payload)) + payload
    return bytes([0, kind, 0, 0]) + bytes(body)


@pytest.mark.parametrize("order, align8", [("<", 8), ("<", 4), (">", 8), (">", 4)])
@pytest.mark.parametrize("frame_len", [0, 1, 2, 3, 4, 7])
def test_hand_made_layouts(order, align8, frame_len):
    frame = b"abcdefg"[:frame_len]
    payload = bytes(range(11))
    raw = _hand_cdr(order, align8, -5, 999_999_999, frame, 480, 640, 2**63 + 7, 12345678901234,
                    b"evt3", True,
                    payload)
    m = parse_event_packet_cdr(raw)
    assert _fields(m) == (-5, 999_999_999, frame.decode(), 480, 640, 2**63 + 7, 12345678901234,
                          "evt3", True,
                          payload)
    # zero copy: the payload is a read-only view into the bytes
    assert not m.events.flags.writeable and m.events.base is not None
    # accepted as bytearray, memoryview and a uint8 array too
    for alt in (bytearray(raw), memoryview(raw), np.frombuffer(raw, np.uint8)):
        assert _fields(parse_event_packet_cdr(alt)) == _fields(m)


def test_known_offsets_xcdr1():
    """frame_id 'ab' (len 3): height at 4+16, seq 8-aligned at
    4+24, encoding at 4+40, events count at 4+52."""
    raw = _hand_cdr("<", 8, 1, 2, b"ab", 3, 4, 5, 6, b"mono", False, b"\x07\x08")
    assert struct.unpack_from("<II", raw, 4 + 16) == (3, 4)
    assert struct.unpack_from("<QQ", raw, 4 + 24) == (5, 6)
    assert struct.unpack_from("<I", raw, 4 + 40) == (5,)
    assert struct.unpack_from("<I", raw, 4 + 52) == (2,) and raw[4 + 56:] == b"\x07\x08"
    m = parse_event_packet_cdr(raw)
    assert (m.height, m.width, m.seq, m.time_base, m.encoding,
            bytes(m.events)) == (3, 4, 5, 6, "mono", b"\x07\x08")


def test_bad_bytes_raise_cdr_error_naming_the_place():
    raw = _hand_cdr("<", 8, 1, 2, b"cam", 3, 4, 5, 6, b"evt3", False, bytes(40))
    parse_event_packet_cdr(raw)
    for cut in range(len(raw) - 1):  # every truncation is refused cleanly
        with pytest.raises(CdrError, match="EventPacket CDR"):
            parse_event_packet_cdr(raw[:cut])
    with pytest.raises(CdrError, match="encapsulation 0003"):
        parse_event_packet_cdr(b"\x00\x03" + raw[2:])
    big = bytearray(raw)
    struct.pack_into("<I", big, 4 + 8, 10**6)  # frame_id length past the end
    with pytest.raises(CdrError, match="frame_id length 1000000 at byte 12"):
        parse_event_packet_cdr(bytes(big))
    nonul = bytearray(raw)
    nonul[4 + 12 + 3] = ord("x")  # frame_id's NUL overwritten
    with pytest.raises(CdrError, match="not NUL-terminated"):
        parse_event_packet_cdr(bytes(nonul))
    assert issubclass(CdrError, ValueError)


def test_stamp_patch_round_trip():
    raw = bytearray(_hand_cdr("<", 8, 1, 2, b"cam", 3, 4, 5, 6, b"evt3", False, b"xy"))
    t = 1_765_000_000_123_456_789
    patch_stamp_cdr(raw, t)
    assert stamp_from_cdr(raw) == t
    m = parse_event_packet_cdr(bytes(raw))
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, bytes(m.events)) == (
        1_765_000_000, 123_456_789, "cam", b"xy")
    with pytest.raises(CdrError):
        patch_stamp_cdr(bytearray(b"\x01\x02"), t)


# ---------------------------------------------------------------------------- against rclpy


def _image_key(m) -> tuple:
    return (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, m.height, m.width,
            m.encoding, m.is_bigendian, m.step, bytes(m.data))


def _rclpy():
    pytest.importorskip("rclpy", reason="rclpy is not importable (make setup; source "
                                        "install/teto_env.sh)")
    msgs = pytest.importorskip("event_camera_msgs.msg",
                               reason="event_camera_msgs is not importable (source "
                                      "install/teto_env.sh)")
    from rclpy.serialization import deserialize_message, serialize_message

    return msgs.EventPacket, serialize_message, deserialize_message


@pytest.mark.ros
def test_against_rclpy_serializer_hand_made():
    import array

    EventPacket, ser, deser = _rclpy()
    rng = np.random.default_rng(0)
    for k, (frame, enc, n) in enumerate([("", "evt3", 0), ("e", "libcaer_cmp", 1),
                                         ("ev", "mono", 2),
                                         ("evc", "", 3), ("event_camera", "trigger", 5),
                                         ("x" * 33, "evt3", 4097)]):
        m = EventPacket()
        m.header.stamp.sec, m.header.stamp.nanosec = 1_700_000_000 + k, 123_456 * k
        m.header.frame_id = frame
        m.height, m.width = 720 + k, 1280 - k
        m.seq, m.time_base = 2**40 + k, (2**64 - 1) if k == 3 else 10**12 * k
        m.encoding, m.is_bigendian = enc, bool(k % 2)
        m.events = array.array("B", rng.integers(0, 256, n).astype(np.uint8).tobytes())
        raw = ser(m)
        got = parse_event_packet_cdr(raw)
        assert _fields(got) == _fields(m) == _fields(deser(raw, EventPacket)), (frame, enc, n)


@pytest.mark.ros
def test_against_rclpy_on_real_bag_messages():
    EventPacket, ser, deser = _rclpy()
    from teto_ros.io.bags import open_bag

    names = [p for p in ("test_data_evt3_trigger", "test_data_libcaer_rollover",
                         "test_data_mono_cd")
             if (DATA / p).is_dir()]
    if not names:
        pytest.skip(f"real bags not found under {DATA} (shared data absent)")
    checked = 0
    for name in names:
        with open_bag(DATA / name) as reader:
            topics = [t.name for t in reader.topics if t.msgtype == EVENT_PACKET_TYPE]
            for i, (_, _, _, raw) in enumerate(reader.raw_messages(topics, cdr=True)):
                if i >= 40:
                    break
                got = parse_event_packet_cdr(raw)
                ref = deser(bytes(raw), EventPacket)
                assert _fields(got) == _fields(ref), (name, i)
                # and what this rclpy serialises from it parses the same
                assert _fields(parse_event_packet_cdr(ser(ref))) == _fields(ref)
                checked += 1
    assert checked > 0


@pytest.mark.slow
@pytest.mark.ros
def test_node_typed_intake_still_works():
    """raw_intake:=false (the typed rclpy path) still tracks; the
    default raw path is covered by test_nodes.py."""
    _rclpy()
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from support.ros import NODE_START_S, Harness, start_node

    from teto_ros.sim.synthetic import SyntheticStream, fill_event_packet

    EventPacket, _, _ = _rclpy()
    h = Harness(domain=70)
    proc = start_node("tracker_node", 70, dict(n_events=10_000, mask_n_wide=1_000,
                                               mask_n_narrow=100,
                                               render_events=2_000, max_tracks=8,
                                               raw_intake=False))
    try:
        h.subscribe("/tracker_node/flow", Image)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)
        pub = h.node.create_publisher(EventPacket, "/event_camera/events", qos)
        assert h.wait_for(lambda: pub.get_subscription_count() > 0,
                          NODE_START_S), "tracker never subscribed"
        stream = SyntheticStream(160, 120, rate_eps=200_000, packet_ms=2.0, seed=5)
        h.publish_paced(pub, lambda: fill_event_packet(EventPacket(), stream.next_packet()),
                        0.002, lambda: h.count("/tracker_node/flow") >= 3)
        h.assert_images("/tracker_node/flow", 3, (160, 120))
    finally:
        rc, out = h.stop(proc)
    assert rc == 0, out


@pytest.mark.ros
def test_image_cdr_against_rclpy():
    """Images the node publishes as bytes deserialise (rclpy) to
    what make_image builds from the same fields, with the same size."""
    _rclpy()
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    f = RclpyFactory()
    rng = np.random.default_rng(1)
    t = 1_700_000_000_987_654_321
    for fields in (flow_fields(rng.standard_normal((5, 7, 2)).astype(np.float32)),
                   image_fields(rng.integers(0, 256, (3, 4, 3)).astype(np.uint8), "rgb8"),
                   mask_fields(rng.random((6, 5)) < 0.5)):
        for frame in ("", "a", "abc", "abcd", "event_camera"):
            ref = make_image(f, fields, t, frame)
            raw = image_cdr(fields, t, frame)
            got = deserialize_message(raw, Image)
            assert _image_key(got) == _image_key(ref)
            assert len(raw) == len(serialize_message(ref)) and stamp_from_cdr(raw) == t
