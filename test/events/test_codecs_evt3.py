"""evt3: hand-computed words, rollovers, sync, triggers, vectors, faults, encoder round trips,
fast decoder == per-word reference on random streams."""

import numpy as np
import pytest

from teto_ros.events.codecs import DecodeError, EncodeError, Evt3Encoder, encode_evt3, make_decoder
from teto_ros.events.evt3 import Evt3Decoder
from teto_ros.events.reference import Evt3ReferenceDecoder, decode_evt3_reference
from teto_ros.events.types import EVENT_DTYPE, TRIGGER_DTYPE, make_events


# every test here runs on both decoder backends (fixture in conftest.py)
pytestmark = pytest.mark.usefixtures("decode_backend")


def words(*ws) -> bytes:
    return np.array(ws, "<u2").tobytes()


def TH(v): return 0x8000 | v          # noqa: E704
def TL(v): return 0x6000 | v          # noqa: E704
def AY(y): return 0x0000 | y          # noqa: E704
def AX(x, p): return 0x2000 | (p << 11) | x   # noqa: E704
def VB(x, p): return 0x3000 | (p << 11) | x   # noqa: E704
def V12(m): return 0x4000 | m         # noqa: E704
def V8(m): return 0x5000 | m          # noqa: E704
def TRIG(ch, edge): return 0xA000 | (ch << 8) | edge   # noqa: E704


def test_hand_computed_message():
    d = make_decoder("evt3", 640, 480)
    out = d.decode(words(TH(0x123), TL(0x456), AY(7), AX(10, 1), AX(11, 0),
                         VB(100, 1), V12(0b100000000101), V8(0b10000001),
                         TRIG(3, 1), TL(0x457), AX(12, 1)), time_base=0)
    t0 = ((0x123 << 12) + 0x456) * 1000
    ev = out.events
    assert ev.dtype == EVENT_DTYPE
    assert ev["x"].tolist() == [10, 11, 100, 102, 111, 112, 119, 12]
    assert ev["y"].tolist() == [7] * 8
    assert ev["polarity"].tolist() == [1, 0, 1, 1, 1, 1, 1, 1]
    assert ev["t"].tolist() == [t0] * 7 + [t0 + 1000]
    assert out.triggers.dtype == TRIGGER_DTYPE
    assert out.triggers.tolist() == [(t0, 3, 1)]
    assert not out.faults


def test_time_base_added():
    out = make_decoder("evt3", 64, 64).decode(words(TH(0), TL(5), AY(1), AX(2, 1)), time_base=77)
    assert out.events["t"].tolist() == [77 + 5000]


def test_sync_drops_until_time_high_then_low():
    d = Evt3Decoder(64, 64)
    # events before TIME_HIGH, and a TIME_LOW before the first TIME_HIGH, are dropped
    out = d.decode(words(AY(1), AX(1, 1), TL(3), AX(2, 1), TH(1), AX(3, 1), TL(4), AX(5, 0)))
    assert out.events["x"].tolist() == [5]
    assert out.events["y"].tolist() == [0]          # the ADDR_Y before sync was dropped
    assert out.events["t"].tolist() == [((1 << 12) + 4) * 1000]
    assert out.faults["unsynced_words"] == 4
    # sync across messages: TIME_HIGH in one, TIME_LOW in the next
    d = Evt3Decoder(64, 64)
    assert d.decode(words(AY(2), TH(2), AX(1, 1))).events.shape[0] == 0
    out = d.decode(words(AX(1, 1), TL(9), AY(3), AX(4, 1)))
    assert out.events.tolist() == [(4, 3, 1, ((2 << 12) + 9) * 1000)]


def test_rollover_threshold_and_state_across_messages():
    d = Evt3Decoder(64, 64)
    a = d.decode(words(TH(4090), TL(1), AY(1), AX(1, 1)))
    # goes back by 5 (< 2048): no rollover, time goes backwards (counted, kept)
    b = d.decode(words(TH(4085), AX(2, 1)))
    # next message: back by 4082 >= 2048 -> one rollover
    c = d.decode(words(TH(3), AX(3, 1), TL(0), AX(4, 1)))
    assert a.events["t"].tolist() == [((4090 << 12) + 1) * 1000]
    assert b.events["t"].tolist() == [((4085 << 12) + 1) * 1000]
    assert b.faults["time_backwards"] == 1
    assert c.events["t"].tolist() == [((1 << 24) + (3 << 12) + 1) * 1000,
                                      ((1 << 24) + (3 << 12)) * 1000]
    assert c.faults["time_backwards"] == 1   # TIME_LOW 0 < the previous low 1
    assert c.events["y"].tolist() == [1, 1]   # y persists across messages


def test_vector_base_persists_and_wraps_across_messages():
    d = Evt3Decoder(2048, 64)
    d.decode(words(TH(0), TL(0), AY(5), VB(20, 0), V12(1)))
    out = d.decode(words(V8(0b11), V12(1 << 11)))
    assert out.events["x"].tolist() == [32, 33, 40 + 11]
    assert out.events["polarity"].tolist() == [0, 0, 0]


def test_reserved_and_ignored_words_and_bounds():
    d = Evt3Decoder(100, 50)
    out = d.decode(words(TH(0), TL(0), 0x9999, 0x1000, 0xB000, 0xC000, 0xD000, 0x7000, 0xE123,
                         0xF000, AY(49), AX(99, 1), AX(100, 1), AY(50), AX(1, 1),
                         AY(10), VB(96, 1), V8(0xFF)))
    assert out.events[["x", "y"]].tolist() == [(99, 49), (96, 10), (97, 10), (98, 10), (99, 10)]
    assert out.faults["reserved_words"] == 5
    assert out.faults["out_of_bounds"] == 2 + 4


def test_odd_byte_count_and_buffer_types():
    import array
    raw = words(TH(0), TL(1), AY(2), AX(3, 1)) + b"\x01"
    for payload in (raw, np.frombuffer(raw, np.uint8), array.array("B", raw), bytearray(raw)):
        out = make_decoder("evt3", 8, 8).decode(payload, 0)
        assert out.events.tolist() == [(3, 2, 1, 1000)]
        assert out.faults["odd_byte_count"] == 1
    # a misaligned numpy view works too
    buf = np.frombuffer(b"\x00" + raw, np.uint8)[1:]
    assert make_decoder("evt3", 8, 8).decode(buf).events.shape == (1,)


def test_bad_geometry_and_unknown_encoding():
    with pytest.raises(DecodeError, match="geometry"):
        make_decoder("evt3", 0, 480)
    with pytest.raises(DecodeError, match="unknown event encoding 'evt4'"):
        make_decoder("evt4", 640, 480)


def test_large_payload_chunks_equal_one_shot():
    rng = np.random.default_rng(3)
    ws = rng.integers(0, 1 << 16, 200_000).astype("<u2")
    ws[:2] = (TH(1), TL(1))
    from teto_ros.events import evt3
    a = Evt3Decoder(1280, 720).decode(ws.tobytes())
    old = evt3.CHUNK_WORDS
    try:
        evt3.CHUNK_WORDS = 777          # other chunk boundaries: state must carry over exactly
        b = Evt3Decoder(1280, 720).decode(ws.tobytes())
    finally:
        evt3.CHUNK_WORDS = old
    assert np.array_equal(a.events, b.events) and np.array_equal(a.triggers, b.triggers)
    assert a.faults == b.faults


@pytest.mark.parametrize("seed", range(6))
def test_fast_equals_reference_on_random_words(seed):
    rng = np.random.default_rng(seed)
    n = 6000
    # biased word mix: all types, garbage, small tolerance steps of TIME_HIGH
    typ = rng.choice(16, n, p=np.array([3, 1, 4, 2, 2, 2, 3, 1, 2, 1, 1, 1, 1, 1, 1, 1]) / 27)
    pay = rng.integers(0, 1 << 12, n)
    ws = ((typ << 12) | pay).astype("<u2")
    W, H = int(rng.integers(1, 2048)), int(rng.integers(1, 2048))
    fast, ref = Evt3Decoder(W, H), Evt3ReferenceDecoder(W, H)
    raw = ws.tobytes()
    cuts = [0, *sorted(rng.integers(0, len(raw), 5).tolist()), len(raw)]
    for a, b in zip(cuts[:-1], cuts[1:]):
        f, r = fast.decode(raw[a:b], 123), ref.decode(raw[a:b], 123)
        assert np.array_equal(f.events, r.events)
        assert np.array_equal(f.triggers, r.triggers)
        assert f.faults == r.faults


def _random_stream(rng, n, span_us, burst=False):
    if burst:
        k = n // 16
        y = rng.integers(0, 720, k).repeat(16)
        x = (rng.integers(0, 1200, k)[:, None] + np.cumsum(rng.integers(1, 6, (k, 16)), 1)).ravel()
        t = np.sort(rng.integers(0, span_us, k)).repeat(16) * 1000
        p = rng.integers(0, 2, k).repeat(16)
        x = np.minimum(x, 1279)
        # keep x strictly increasing inside bursts where clipped: drop duplicates in order
        keep = np.ones(x.shape[0], bool)
        keep[1:] = ~((x[1:] == x[:-1]) & (y[1:] == y[:-1]) & (t[1:] == t[:-1]))
        return make_events(x[keep], y[keep], p[keep], t[keep])
    t = np.sort(rng.integers(0, span_us, n)) * 1000
    return make_events(rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n), t)


@pytest.mark.parametrize("burst", [False, True])
def test_encode_decode_round_trip_with_rollovers_across_packets(burst):
    rng = np.random.default_rng(11)
    ev = _random_stream(rng, 40_000, 50_000_000, burst)   # 50 s: two rollovers of 16.8 s
    tr = np.zeros(5, TRIGGER_DTYPE)
    tr["t"] = np.sort(rng.integers(0, 50_000_000, 5)) * 1000
    tr["channel"] = [0, 1, 2, 3, 15]
    tr["edge"] = [1, 0, 1, 0, 1]
    enc = Evt3Encoder()
    packets = enc.encode_packets(ev, tr, events_per_packet=1000)
    dec, ref = Evt3Decoder(1280, 720), Evt3ReferenceDecoder(1280, 720)
    outs = [dec.decode(p) for p in packets]
    got = np.concatenate([o.events for o in outs])
    assert np.array_equal(got, ev)
    assert np.array_equal(np.concatenate([o.triggers for o in outs]), tr)
    assert all(not o.faults for o in outs)
    refs = np.concatenate([ref.decode(p).events for p in packets[:5]])
    assert np.array_equal(refs, np.concatenate([o.events for o in outs[:5]]))
    w = np.frombuffer(b"".join(packets), "<u2") >> 12
    if burst:
        assert np.count_nonzero(w == 0x4) > 0 and np.count_nonzero(w == 0x3) > 0
        assert w.shape[0] < 0.6 * ev.shape[0]   # vectors make it compact
    # time words only when needed: never two TIME_LOW in a row
    tl = w == 0x6
    assert not np.any(tl[1:] & tl[:-1])


def test_encoder_hand_computed_words():
    ev = make_events([5, 6, 7, 9, 20], [3, 3, 3, 3, 4], [1, 1, 1, 1, 0],
                     np.array([1, 1, 1, 1, 2]) * 1000 + (1 << 12) * 1000 * 2)
    got = np.frombuffer(encode_evt3(ev), "<u2").tolist()
    assert got == [TH(2), TL(1), AY(3), VB(5, 1), V8(0b10111), TL(2), AY(4), AX(20, 0)]


def test_encoder_rejects_bad_input():
    ev = make_events([1, 2], [1, 1], [1, 1], [2000, 1000])
    with pytest.raises(EncodeError, match="decreases at index 1"):
        encode_evt3(ev)
    with pytest.raises(EncodeError, match="x >= 2048"):
        encode_evt3(make_events([4000], [1], [1], [0]))
    enc = Evt3Encoder()
    enc.encode(make_events([1], [1], [1], [5000]))
    with pytest.raises(EncodeError, match="previous packet"):
        enc.encode(make_events([1], [1], [1], [1000]))


def test_reference_function_signature():
    raw = words(TH(0), TL(2), AY(1), AX(1, 0))
    out = decode_evt3_reference(raw)
    assert out.events.tolist() == [(1, 1, 0, 2000)]
