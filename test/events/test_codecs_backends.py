"""Decoder backends (numba kernel / numpy): selection and fallback, identical results and state
on random streams (both == per-word reference), buffer kinds, time_base range, numba cache dir."""

from collections import Counter

import numpy as np
import pytest

from teto_ros.events import codec_common, codec_kernels, lazy_kernels
from teto_ros.events.codecs import (DecodeError, StreamDecoder, decode_backend, encode_evt3,
                                    make_decoder)
from teto_ros.events.evt3 import Evt3Decoder
from teto_ros.events.libcaer import LibcaerCmpDecoder
from teto_ros.events.reference import Evt3ReferenceDecoder, decode_libcaer_cmp_reference
from teto_ros.events.types import make_events

needs_numba = pytest.mark.skipif(not codec_kernels.available(),
                                 reason=f"numba backend unavailable: {codec_kernels.error()}")
STATE = ("synced", "seen_high", "high_raw", "rollovers", "low", "y", "base_x", "vpol",
         "last_t_ns", "t_us", "total_events")


def words(*ws) -> bytes:
    return np.array(ws, "<u2").tobytes()


def evt3_words(rng, n):
    """All word types, garbage, small TIME_HIGH steps back (tolerance), big ones (rollovers)."""
    typ = rng.choice(16, n, p=np.array([3, 1, 4, 2, 2, 2, 3, 1, 2, 1, 1, 1, 1, 1, 1, 1]) / 27)
    pay = rng.integers(0, 1 << 12, n)
    return ((typ << 12) | pay).astype("<u2")


def test_backend_selection_and_errors(monkeypatch):
    assert make_decoder("evt3", 64, 64, backend="numpy").backend == "numpy"
    assert make_decoder("libcaer_cmp", 64, 64, backend=" NumPy ").backend == "numpy"
    expect = "numba" if codec_kernels.available() else "numpy"
    assert make_decoder("evt3", 64, 64, backend="auto").backend == expect
    assert decode_backend("auto") == expect
    assert make_decoder("mono", backend="numba").backend == "numpy"   # fixed records: numpy only
    for enc in ("evt3", "libcaer_cmp", "libcaer", "mono", "trigger"):
        with pytest.raises(DecodeError, match="unknown decode backend 'cuda'"):
            make_decoder(enc, 64, 64, backend="cuda")
    monkeypatch.setattr(codec_common, "DEFAULT_BACKEND", "numpy")
    assert Evt3Decoder(64, 64).backend == "numpy" and StreamDecoder().backend == "numpy"
    monkeypatch.setattr(codec_common, "DEFAULT_BACKEND", "fast")
    with pytest.raises(DecodeError, match="TETO_DECODE_BACKEND"):
        StreamDecoder()


def test_numba_missing_falls_back(monkeypatch):
    monkeypatch.setitem(codec_kernels._STATE, "kernels", None)
    monkeypatch.setitem(codec_kernels._STATE, "error", "ImportError: No module named 'numba'")
    assert make_decoder("evt3", 64, 64).backend == "numpy"
    assert make_decoder("libcaer_cmp", 64, 64, backend="auto").backend == "numpy"
    with pytest.raises(DecodeError, match="'numba' unavailable: ImportError"):
        make_decoder("evt3", 64, 64, backend="numba")
    out = make_decoder("evt3", 64, 64).decode(words(0x8001, 0x6002, 0x0003, 0x2004))
    assert out.events.tolist() == [(4, 3, 0, ((1 << 12) + 2) * 1000)]


@needs_numba
def test_kernels_report_compile_time():
    assert codec_kernels.load() is not None and codec_kernels.error() is None
    assert codec_kernels.compile_seconds() > 0


@needs_numba
@pytest.mark.parametrize("seed", range(5))
def test_evt3_backends_equal_reference_and_each_other_with_state(seed):
    rng = np.random.default_rng(100 + seed)
    ws = evt3_words(rng, 8000)
    if seed % 2:
        ws[:2] = (0x8000 | 4090, 0x6000)     # start synced near a rollover
    W, H = (int(rng.integers(1, 2048)), int(rng.integers(1, 2048))) if seed < 3 else (1280, 720)
    raw = ws.tobytes()
    cuts = [0, *sorted(rng.integers(0, len(raw), 6).tolist()), len(raw)]   # odd cuts too
    nb, npy, ref = Evt3Decoder(W, H, "numba"), Evt3Decoder(W, H,
                                                           "numpy"), Evt3ReferenceDecoder(W, H)
    for j, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        if j == 3:                            # as after a seq gap
            nb.resync()
            npy.resync()
            ref.synced = ref.seen_high = False
        tb = 5 * j
        o1, o2, r = nb.decode(raw[a:b], tb), npy.decode(raw[a:b], tb), ref.decode(raw[a:b], tb)
        for o in (o1, o2):
            assert np.array_equal(o.events, r.events)
            assert np.array_equal(o.triggers, r.triggers)
            assert o.faults == r.faults
        assert {k: getattr(nb, k) for k in STATE} == {k: getattr(npy, k) for k in STATE}
        assert nb.last_t_ns == ref.last_t and nb.y == ref.y and nb.base_x == ref.base_x


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_evt3_hand_computed_edge_cases(backend):
    d = Evt3Decoder(100, 50, backend)
    # vector crossing the right edge, x wrapping at 16 bits, y out of bounds, trigger
    out = d.decode(words(0x8000, 0x6001, 0x0000 | 10, 0x3000 | 95, 0x4FFF, 0x0000 | 60,
                         0x3000 | 1, 0x5000 | 0x81, 0xA000 | 0x500 | 1, 0x9999))
    assert out.events["x"].tolist() == [95, 96, 97, 98, 99]
    assert out.faults == {"out_of_bounds": 7 + 2, "reserved_words": 1}
    assert out.triggers.tolist() == [(1000, 5, 1)]
    assert d.base_x == 1 + 8
    d._st[6] = 0xFFFC                               # base_x near the 16-bit wrap
    out = d.decode(words(0x0000 | 3, 0x4000 | 0xFFF))
    assert out.events["x"].tolist() == list(range(0, 8)) and d.base_x == 8
    assert out.faults["out_of_bounds"] == 4


@needs_numba
@pytest.mark.parametrize("seed", range(4))
def test_libcaer_cmp_backends_equal_reference_across_messages(seed):
    rng = np.random.default_rng(200 + seed)
    TB = 1_700_000_000_000_000_000
    nb, npy = LibcaerCmpDecoder(900, 700, "numba"), LibcaerCmpDecoder(900, 700, "numpy")
    for j in range(4):
        ws = rng.integers(0, 1 << 16, 3000).astype("<u2")
        ws[rng.random(3000) < 0.7] &= 0x5FFF
        raw = ws.tobytes() + (b"\x01" if j == 2 else b"")
        tb = TB + int(rng.integers(-10**6, 10**6))
        r = decode_libcaer_cmp_reference(raw, tb, 900, 700)
        last = npy.last_t_ns
        o1, o2 = nb.decode(raw, tb), npy.decode(raw, tb)
        assert np.array_equal(o1.events, r.events) and np.array_equal(o2.events, r.events)
        assert o1.faults == o2.faults
        # the reference is per message: the decoders also compare against the previous message
        extra = int(last is not None and r.events.shape[0] > 0 and r.events["t"][0] < last)
        assert o1.faults.get("time_backwards", 0) == r.faults.get("time_backwards", 0) + extra
        assert {k: v for k, v in o1.faults.items() if k != "time_backwards"} == \
            {k: v for k, v in r.faults.items() if k != "time_backwards"}
        assert nb.last_t_ns == npy.last_t_ns
    assert nb.last_t_ns is not None
    nb.reset()
    assert nb.last_t_ns is None


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_buffer_kinds_misaligned_strided_readonly(backend):
    raw = words(0x8000, 0x6001, 0x0002, 0x2003, 0x3004, 0x4005)
    want = [(3, 2, 0, 1000), (4, 2, 0, 1000), (6, 2, 0, 1000)]
    mis = np.frombuffer(b"\x00" + raw, np.uint8)[1:]
    strided = np.zeros(2 * len(raw), np.uint8)
    strided[::2] = np.frombuffer(raw, np.uint8)
    for payload in (raw, mis, strided[::2], np.frombuffer(raw, np.uint8).copy(), memoryview(raw)):
        assert make_decoder("evt3", 64, 64, backend).decode(payload).events.tolist() == want
    u16 = np.frombuffer(raw, "<u2")                  # a uint16 array is read as its bytes
    assert make_decoder("evt3", 64, 64, backend).decode(u16).events.tolist() == want


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_time_base_out_of_range(backend):
    for enc in ("evt3", "libcaer_cmp", "libcaer", "mono"):
        d = make_decoder(enc, 64, 64, backend)
        with pytest.raises(DecodeError, match=r"time_base .* beyond 2\^62 ns: event times would"):
            d.decode(words(0x8000, 0x6001), 1 << 63)
    # StreamDecoder counts it and carries on
    from types import SimpleNamespace as NS

    def pkt(payload, seq, time_base):
        return NS(header=NS(stamp=NS(sec=1, nanosec=0)), width=64, height=64, seq=seq,
                  time_base=time_base, encoding="evt3", is_bigendian=False, events=payload)
    sd = StreamDecoder(backend=backend)
    out = sd.decode_message(pkt(words(0x8000, 0x6001, 0x2001), 1, 1 << 64))
    assert out.events.shape == (0,) and out.faults["bad_message"] == 1
    ok = sd.decode_message(pkt(encode_evt3(make_events([1], [2], [1], [3000])), 2, 0))
    assert ok.events.tolist() == [(1, 2, 1, 3000)]


def test_cache_dir_fallback_when_package_read_only(monkeypatch, tmp_path):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(lazy_kernels.os, "access", lambda p, mode: False)
    lazy_kernels.ensure_cache_dir()
    want = tmp_path / ".cache" / "teto_ros" / "numba"
    assert lazy_kernels.os.environ["NUMBA_CACHE_DIR"] == str(want) and want.is_dir()
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/somewhere/else")     # a user setting is kept
    lazy_kernels.ensure_cache_dir()
    assert lazy_kernels.os.environ["NUMBA_CACHE_DIR"] == "/somewhere/else"


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
@pytest.mark.parametrize("geometry", [(640, 480), (0, 0)])
def test_libcaer_equals_reference_across_messages(backend, geometry):
    from teto_ros.events.libcaer import LibcaerDecoder
    from teto_ros.events.reference import LibcaerReferenceDecoder
    rng = np.random.default_rng(7)
    dec, ref = LibcaerDecoder(*geometry, backend=backend), LibcaerReferenceDecoder(*geometry)
    assert dec.backend == backend
    seen = Counter()
    for j in range(5):
        n = 400
        rec = np.zeros(n, np.dtype([("d", "<u4"), ("ts", "<i4")]))
        rec["d"] = ((rng.integers(0, 700, n) << 17) | (rng.integers(0, 520, n) << 2)
                    | (rng.integers(0, 2, n) << 1) | (rng.random(n) < 0.9))
        ts = np.sort(rng.integers(-(1 << 31), (1 << 31) - 1, n))
        ts = np.roll(ts, int(rng.integers(0, n)))             # a rollover inside the message
        rec["ts"] = ts if j != 3 else ts[::-1]                # many decreases in message 3
        raw = rec.tobytes() + (b"\x00" * 3 if j == 2 else b"")
        tb = 10**18 + j
        o, r = dec.decode(raw, tb), ref.decode(raw, tb)
        assert np.array_equal(o.events, r.events) and o.faults == r.faults
        assert dec.last_t_ns == r.events["t"][-1] == ref.last_t
        seen.update(o.faults)
    assert {"invalid_events", "odd_byte_count", "time_backwards"} <= set(seen)
    assert ("out_of_bounds" in seen) == (geometry[0] > 0)
    assert o.triggers.shape == (0,)
    dec.reset()
    assert dec.last_t_ns is None
