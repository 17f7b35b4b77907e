"""Fuzz: seeded corpora of mutated packets and bags (issue 10).

Thousands of damaged event messages go through the StreamDecoder and the tracking pipeline,
damaged bags through ``events stats``: nothing raises beyond the documented error types,
every case stays within a time and a memory bound, and the pipeline never makes more
outputs due than its per-message cap. Deterministic (fixed seeds): a failure names its case.
"""

from __future__ import annotations

import sys
import time
import tracemalloc

import numpy as np
import pytest

from teto_ros.contract.params import PipelineConfig
from teto_ros.events.codecs import (
    Evt3Encoder,
    StreamDecoder,
    encode_libcaer,
    encode_libcaer_cmp,
    encode_mono,
)
from teto_ros.events.types import make_events
from teto_ros.io import msgs
from teto_ros.motion.pipeline import TrackingPipeline

W, H = 64, 48
ENCODINGS = ("evt3", "libcaer_cmp", "libcaer", "mono", "trigger", "bogus")
# CPU-time bound per case (this process, all threads): a case takes milliseconds, a runaway
# (all outputs of a +20 s jump due at once) CPU-minutes; CPU time, unlike wall time, does not
# grow with the machine's load. One-time costs are not per-message work: a case that imports
# a module (the pipeline's lazy imports, e.g. scipy.spatial at the first re-seed: seconds
# under tracemalloc) is held to the memory bound only, and numba kernels are compiled by an
# untimed warm-up pass over another corpus.
CASE_CPU_S = 5.0
CASE_MB = 64  # traced memory bound per case
MAX_EVENTS_PER_BYTE = 6  # the densest encoding: an evt3 VECT_12 word, 12 events in 2 bytes


def _events(rng, n, t0):
    t = t0 + np.sort(rng.integers(0, 1_000_000, n)) // 1000 * 1000
    return make_events(rng.integers(0, W, n), rng.integers(0, H, n), rng.integers(0, 2, n), t)


def _valid(rng, enc, i, encoder):
    ev = _events(rng, int(rng.integers(1, 300)), i * 1_000_000)
    if enc == "evt3":
        return encoder.encode(ev), 0
    tb = int(ev["t"][0])
    if enc == "libcaer_cmp":
        return encode_libcaer_cmp(ev, tb), tb
    if enc == "libcaer":
        return encode_libcaer(ev, tb), tb
    return encode_mono(ev, tb), tb


def _mutate(rng, payload: bytes) -> bytes:
    b = bytearray(payload)
    kind = int(rng.integers(0, 6))
    if kind == 0 and b:  # random bytes over a stretch
        a = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, 65))
        b[a:a + n] = rng.integers(0, 256, min(n, len(b) - a), dtype=np.uint8).tobytes()
    elif kind == 1:  # truncated (odd sizes included)
        b = b[:int(rng.integers(0, len(b) + 1))]
    elif kind == 2 and b:  # bit flips
        for _ in range(int(rng.integers(1, 9))):
            j = int(rng.integers(0, len(b)))
            b[j] ^= 1 << int(rng.integers(0, 8))
    elif kind == 3:  # all random
        b = bytearray(rng.integers(0, 256, int(rng.integers(0, 2048)), dtype=np.uint8).tobytes())
    elif kind == 4 and len(b) >= 2:  # time words only (evt3 TIME_HIGH / TIME_LOW garbage)
        w = np.frombuffer(bytes(b[:len(b) // 2 * 2]), "<u2").copy()
        k = rng.integers(0, len(w), max(1, len(w) // 8))
        w[k] = (rng.choice([0x6, 0x8], len(k)) << 12) | rng.integers(0, 4096, len(k))
        b = bytearray(w.tobytes())
    return bytes(b)  # kind 5: unchanged


def _corpus(seed: int, n: int):
    """``n`` (encoding, payload, width, height, seq, time_base) cases, mostly damaged."""
    rng = np.random.default_rng(seed)
    enc3 = Evt3Encoder()
    seq = 0
    for i in range(n):
        enc = ENCODINGS[int(rng.integers(0, 4))] if rng.random() < 0.9 else str(
            rng.choice(ENCODINGS))
        base = enc if enc in ("evt3", "libcaer_cmp", "libcaer", "mono") else "mono"
        payload, tb = _valid(rng, base, i, enc3)
        if rng.random() < 0.7:
            payload = _mutate(rng, payload)
        w, h = W, H
        r = rng.random()
        if r < 0.03:
            w, h = 65535, 65535
        elif r < 0.05:
            w, h = 0, int(rng.integers(0, 3))
        elif r < 0.07:
            w = 65535
        r = rng.random()
        if r < 0.05:
            seq = int(rng.integers(0, 1 << 64, dtype=np.uint64))
        elif r < 0.1:
            seq = max(0, seq - int(rng.integers(1, 100)))
        else:
            seq += 1 + int(rng.random() < 0.05) * int(rng.integers(1, 1000))
        seq %= 1 << 64
        if rng.random() < 0.03:
            tb = [(1 << 63) - 1, 1 << 62, (1 << 64) - 1, 0][int(rng.integers(0, 4))]
        yield enc, payload, w, h, seq, tb


def _bounded(fn, what):
    """Run one case: at most :data:`CASE_MB` traced memory and :data:`CASE_CPU_S` CPU time."""
    n_modules = len(sys.modules)
    tracemalloc.start()
    c0 = time.process_time()
    try:
        fn()
    finally:
        cpu = time.process_time() - c0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < CASE_MB * 2**20, f"{what}: {peak / 2**20:.0f} MB"
    if len(sys.modules) == n_modules:  # (a one-time import is not the case's work)
        assert cpu < CASE_CPU_S, f"{what}: {cpu:.2f} CPU s"


def test_stream_decoder_survives_3000_mutated_packets():
    sd = StreamDecoder()
    total = 0
    for k, (enc, pay, w, h, seq, tb) in enumerate(_corpus(1, 3000)):
        msg = msgs.event_packet(pay, w, h, enc, seq=seq, time_base=tb)
        out = sd.decode_message(msg)  # never raises
        assert out.events.dtype.names == ("x", "y", "polarity", "t"), k
        if out.events.shape[0] and w > 0 and h > 0:  # (libcaer, mono need no geometry)
            assert int(out.events["x"].max()) < w and int(out.events["y"].max()) < h, k
        if out.events.shape[0]:
            t = out.events["t"]
            assert int(t.min()) > -(1 << 62) - (1 << 61) and int(t.max()) < (1 << 63) - 1, k
        total += out.events.shape[0]
    assert sd.messages == 3000 and total > 10_000
    assert sd.lost_messages < 3000 * 1000  # seq jumps are not counted as losses
    assert sd.faults["seq_jump"] > 0 and sd.faults["bad_message"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3])
def test_pipeline_work_per_message_is_bounded(seed):
    cfg = PipelineConfig.from_mapping(dict(n_events=2_000, mask_n_wide=200, mask_n_narrow=20,
                                           render_events=500, max_tracks=8, rate_hz=30.0))
    pipe = TrackingPipeline(cfg)
    cap = pipe.max_outputs_per_message()
    warm = Evt3Encoder()  # kernels load and compile at the first outputs: not timed
    rng = np.random.default_rng(0)
    for i in range(30):
        pipe.push_message(msgs.event_packet(warm.encode(_events(rng, 200, i * 1_000_000)), W, H))
        list(pipe.iter_due(render=()))
    # the damaged cases reach more code paths (and kernels) than clean data: one untimed pass
    # over another corpus, in a pipeline of its own
    other = TrackingPipeline(cfg)
    for enc, pay, w, h, seq, tb in _corpus(100 + seed, 200):
        other.push_message(msgs.event_packet(pay, w, h, enc, seq=seq, time_base=tb))
        list(other.iter_due(render=()))
    outputs = 0
    for k, (enc, pay, w, h, seq, tb) in enumerate(_corpus(seed, 600)):
        msg = msgs.event_packet(pay, w, h, enc, seq=seq, time_base=tb)

        def step():
            nonlocal outputs
            e0 = pipe.events_in
            pipe.push_message(msg)
            # counted work: events in proportion to the payload, outputs within the cap
            assert pipe.events_in - e0 <= MAX_EVENTS_PER_BYTE * len(pay), k
            assert pipe.due_count() <= cap, k
            n = sum(1 for _ in pipe.iter_due(render=()))
            assert n <= cap, k
            outputs += n

        _bounded(step, f"seed {seed} case {k} ({enc}, {w}x{h})")
    st = pipe.stats()
    assert outputs > 0 and st["messages"] == 630
    assert st["dropped_outputs"] == 0  # offline: nothing dropped
    assert pipe.width is None or (pipe.width <= cfg.max_width and pipe.height <= cfg.max_height)


@pytest.mark.slow
def test_events_stats_on_mutated_bags(tmp_path, repo_root):
    """Damaged copies of a small bag: ``events stats`` reports or refuses each, never crashes."""
    from teto_ros.commands.events import event_stats
    from teto_ros.io.bags import BagError, BagWriter

    src = tmp_path / "src.mcap"
    with BagWriter(tmp_path / "srcbag") as wr:
        wr.add_topic("/ev", "event_camera_msgs/msg/EventPacket")
        for i, (enc, pay, w, h, seq, tb) in enumerate(_corpus(4, 200)):
            m = msgs.event_packet(pay, w, h, enc, seq=seq, time_base=tb, store=wr.typestore)
            wr.write("/ev", 10**18 + i * 10**6, m)
    (tmp_path / "srcbag" / "srcbag_0.mcap").rename(src)
    data = src.read_bytes()
    assert event_stats(src)["messages"] == 200  # readers and kernels loaded: not measured
    rng = np.random.default_rng(5)
    outcomes = {"read": 0, "refused": 0}
    for k in range(40):
        b = bytearray(data)
        if k % 3 == 0:
            b = b[:int(rng.integers(8, len(b)))]
        else:
            for _ in range(int(rng.integers(1, 5))):
                a = int(rng.integers(0, len(b) - 64))
                b[a:a + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        p = tmp_path / f"m{k}.mcap"
        p.write_bytes(bytes(b))

        def run():
            try:
                d = event_stats(p)
            except (BagError, ValueError):
                outcomes["refused"] += 1
                return
            outcomes["read"] += 1
            assert d["messages"] <= 200

        _bounded(run, f"mutated bag {k}")
    assert outcomes["read"] > 0 and outcomes["refused"] > 0, outcomes
