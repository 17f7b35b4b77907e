"""libcaer_cmp / libcaer / mono / trigger decoders and encoders: known answers, round trips,
fast == reference, bad input."""

import numpy as np
import pytest

from teto_ros.events.codecs import (EncodeError, encode_libcaer, encode_libcaer_cmp, encode_mono,
                                    make_decoder)
from teto_ros.events.libcaer import EncodeError as LibcaerEncodeError
from teto_ros.events.reference import decode_libcaer_cmp_reference
from teto_ros.events.types import make_events

# every test here runs on both decoder backends (fixture in conftest.py)
pytestmark = pytest.mark.usefixtures("decode_backend")


TB = 1_700_000_000_000_000_000


def words(*ws) -> bytes:
    return np.array(ws, "<u2").tobytes()


def test_encode_error_types_are_value_errors():
    assert issubclass(EncodeError, ValueError) and issubclass(LibcaerEncodeError, ValueError)


def test_libcaer_cmp_hand_computed():
    # TIME_HIGH 1, TIME_LOW 2, ADDR_X 5, ADDR_Y(7, ON),
    # VECT_BASE_Y(10, OFF), VECT_8(0b101), VECT_8(1)
    raw = words(0x0001, 0x1002, 0x2005, 0x3000 | 0x800 | 7, 0x4000 | 10, 0x5005, 0x5001, 0x9000)
    out = make_decoder("libcaer_cmp", 64, 64).decode(raw, TB)
    t = TB + 1000 * ((1 << 12) | 2)
    assert out.events.tolist() == [(5, 7, 1, t), (5, 10, 0, t), (5, 12, 0, t), (5, 18, 0, t)]
    assert out.faults["reserved_words"] == 1


def test_libcaer_cmp_self_contained_per_message():
    d = make_decoder("libcaer_cmp", 64, 64)
    d.decode(words(0x0003, 0x1004, 0x2009, 0x3001), TB)
    out = d.decode(words(0x3002), TB + 5)        # state restarts at 0: x = 0, dt = 0
    assert out.events.tolist() == [(0, 2, 0, TB + 5)]


def test_libcaer_cmp_bounds_and_odd_bytes():
    raw = words(0x2040, 0x3001, 0x2001, 0x3040, 0x3001) + b"\x00"
    out = make_decoder("libcaer_cmp", 64, 64).decode(raw, 0)
    assert out.events[["x", "y"]].tolist() == [(1, 1)]
    assert out.faults["out_of_bounds"] == 2 and out.faults["odd_byte_count"] == 1


@pytest.mark.parametrize("seed", range(4))
def test_libcaer_cmp_fast_equals_reference_random(seed):
    rng = np.random.default_rng(seed)
    ws = rng.integers(0, 1 << 16, 5000).astype("<u2")
    ws[rng.random(5000) < 0.6] &= 0x5FFF          # mostly valid types
    ws = np.where((ws >> 12) > 5, ws & 0x3FFF, ws).astype("<u2")
    ws[::97] = 0xF123                              # some garbage
    f = make_decoder("libcaer_cmp", 900, 700).decode(ws.tobytes(), TB)
    r = decode_libcaer_cmp_reference(ws.tobytes(), TB, 900, 700)
    assert np.array_equal(f.events, r.events)
    assert f.faults == r.faults


def test_libcaer_cmp_round_trip_with_vectors():
    rng = np.random.default_rng(5)
    k = 800
    x = rng.integers(0, 640, k).repeat(8)
    y = (rng.integers(0, 400, k)[:, None] + np.cumsum(rng.integers(1, 5, (k, 8)), 1)).ravel()
    t = TB + np.sort(rng.integers(0, 5_000_000, k)).repeat(8) * 1000
    ev = make_events(x, y, rng.integers(0, 2, k).repeat(8), t)
    single = make_events(rng.integers(0, 640, 500), rng.integers(0, 480, 500),
                         rng.integers(0, 2, 500),
                         TB + np.sort(rng.integers(0, 5_000_000, 500)) * 1000)
    for e in (ev, single):
        raw = encode_libcaer_cmp(e, TB)
        out = make_decoder("libcaer_cmp", 640, 480).decode(raw, TB)
        assert np.array_equal(out.events, e) and not out.faults
        ref = decode_libcaer_cmp_reference(raw, TB)
        assert np.array_equal(ref.events, e)
    w = np.frombuffer(encode_libcaer_cmp(ev, TB), "<u2") >> 12
    assert np.count_nonzero(w == 5) > 0 and np.count_nonzero(w == 4) > 0


def test_libcaer_cmp_encoder_rejects():
    with pytest.raises(EncodeError, match="earlier than time_base"):
        encode_libcaer_cmp(make_events([1], [1], [1], [TB - 1000]), TB)
    with pytest.raises(EncodeError, match="2\\^24"):
        encode_libcaer_cmp(make_events([1], [1], [1], [TB + (1 << 24) * 1000]), TB)


def test_libcaer_known_answer_and_rollover():
    rec = np.zeros(4, np.dtype([("d", "<u4"), ("ts", "<i4")]))
    # x=3 y=4 ON valid; x=5 y=6 OFF valid; invalid record; after rollover x=7 y=8 ON
    rec["d"] = [(3 << 17) | (4 << 2) | 2 | 1, (5 << 17) | (6 << 2) | 1, (1 << 17) | 2,
                (7 << 17) | (8 << 2) | 3]
    rec["ts"] = [2_000_000_000, 2_100_000_000, 2_100_000_001, 5]
    out = make_decoder("libcaer", 640, 480).decode(rec.tobytes(), 1000)
    assert out.events.tolist() == [(3, 4, 1, 1000 + 2_000_000_000_000),
                                   (5, 6, 0, 1000 + 2_100_000_000_000),
                                   (7, 8, 1, 1000 + 1000 * (5 + (1 << 31)))]
    assert out.faults["invalid_events"] == 1


def test_libcaer_round_trip_and_bounds():
    ev = make_events([1, 700, 3], [2, 3, 500], [1, 0, 1], [TB, TB + 1000, TB + 5000])
    out = make_decoder("libcaer", 640, 480).decode(encode_libcaer(ev, TB), TB)
    assert out.events.tolist() == [ev[0].tolist()]
    assert out.faults["out_of_bounds"] == 2
    out = make_decoder("libcaer", 0, 0).decode(encode_libcaer(ev, TB), TB)   # no bounds check
    assert np.array_equal(out.events, ev)


def test_mono_known_answer_round_trip_and_backwards():
    q = np.array([(1 << 63) | (9 << 48) | (8 << 32) | 100, (2 << 48) | (3 << 32) | 50], "<u8")
    d = make_decoder("mono", 640, 480)
    out = d.decode(q.tobytes(), 10)
    assert out.events.tolist() == [(8, 9, 1, 110), (3, 2, 0, 60)]
    assert out.faults["time_backwards"] == 1
    ev = make_events([1, 2], [3, 4], [0, 1], [TB + 5, TB + 7])
    assert np.array_equal(make_decoder("mono").decode(encode_mono(ev, TB), TB).events, ev)
    out = d.decode(q.tobytes()[:12], 0)
    assert out.faults["odd_byte_count"] == 1 and out.events.shape == (1,)


def test_trigger_encoding():
    q = np.array([(1 << 63) | (2 << 48) | 30, (5 << 48) | 40], "<u8")
    out = make_decoder("trigger").decode(q.tobytes(), 1000)
    assert out.triggers.tolist() == [(1030, 2, 1), (1040, 5, 0)]
    assert out.events.shape == (0,)


def test_libcaer_cmp_large_message_chunked_equals_one_shot():
    from teto_ros.events import libcaer
    rng = np.random.default_rng(8)
    n = 60_000
    ev = make_events(rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n),
                     TB + np.sort(rng.integers(0, 10_000_000, n)) * 1000)
    raw = encode_libcaer_cmp(ev, TB)
    assert len(raw) // 2 > libcaer.CHUNK_WORDS
    a = make_decoder("libcaer_cmp", 640, 480).decode(raw, TB)
    old = libcaer.CHUNK_WORDS
    try:
        libcaer.CHUNK_WORDS = 777
        b = make_decoder("libcaer_cmp", 640, 480).decode(raw, TB)
    finally:
        libcaer.CHUNK_WORDS = old
    assert np.array_equal(a.events, ev) and np.array_equal(b.events, ev)
