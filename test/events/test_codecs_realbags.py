"""Decoders on the real recordings (event_camera_codecs' test bags), read directly with rosbags:
the checksums must equal the upstream test suite's (see shared/docs/event_formats.md)."""


import numpy as np
import pytest

from support import SHARED_DATA
from teto_ros.events.codecs import StreamDecoder
from teto_ros.events.reference import Evt3ReferenceDecoder

# every test here runs on both decoder backends (fixture in conftest.py)
pytestmark = pytest.mark.usefixtures("decode_backend")


DATA = SHARED_DATA / "real_bags"

def _messages(name):
    if not (DATA / name).is_dir():
        pytest.skip(f"real bag {name} not found under {DATA} (shared data absent)")
    from rosbags.rosbag2 import Reader

    from teto_ros.io.typestore import get_typestore  # EventPacket / EventArray registered by name
    store = get_typestore()
    with Reader(DATA / name) as reader:
        return [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()]


def _decode_all(msgs):
    sd = StreamDecoder(strict=True)
    outs = [sd.decode_message(m) for m in msgs]
    ev = np.concatenate([o.events for o in outs])
    tr = np.concatenate([o.triggers for o in outs])
    return sd, ev, tr


def _sums(ev):
    return (int(ev["t"].astype(np.uint64).sum(dtype=np.uint64)), int(ev["x"].sum(dtype=np.int64)),
            int(ev["y"].sum(dtype=np.int64)), int(ev["polarity"].sum(dtype=np.int64)))


def test_evt3_trigger_bag():
    msgs = _messages("test_data_evt3_trigger")
    assert len(msgs) == 105
    sd, ev, tr = _decode_all(msgs)
    assert _sums(ev) == (1222326831810000, 42078718, 31656267, 41439)
    assert int(tr["t"].sum()) == 29096982000
    assert int(tr["edge"].sum()) == 1 and int(tr["channel"].sum()) == 0
    assert sd.lost_messages == 0 and sd.width == 1280 and sd.height == 720
    # the per-word reference agrees on the first messages
    ref = Evt3ReferenceDecoder(1280, 720)
    r = np.concatenate([ref.decode(m.events).events for m in msgs[:10]])
    assert np.array_equal(r, ev[: r.shape[0]])
    # ROS time: offset from header stamp - first sensor time of a message
    assert sd.timesync.offset_ns is not None
    stamp0 = msgs[0].header.stamp.sec * 10**9 + msgs[0].header.stamp.nanosec
    assert abs(sd.to_ros(int(ev["t"][0])) - stamp0) < 10**9


def test_libcaer_rollover_bag():
    msgs = _messages("test_data_libcaer_rollover")
    assert len(msgs) == 201 and msgs[0].encoding == "libcaer"
    sd, ev, _ = _decode_all(msgs)
    assert _sums(ev) == (15762826572202229126, 111651612, 82801007, 181908)


def test_mono_bag_event_array_msgs():
    msgs = _messages("test_data_mono_cd")
    assert len(msgs) == 2 and msgs[0].encoding == "mono"
    sd, ev, _ = _decode_all(msgs)
    assert _sums(ev) == (4950000, 34450, 26450, 50)
