"""Bounded work per message: a jump inside a packet, a burst of due outputs, a bogus geometry
(issue 10, items 1 and 2)."""

from __future__ import annotations

import numpy as np

from teto_ros.contract.params import PipelineConfig
from teto_ros.events.codecs import Evt3Encoder
from teto_ros.events.types import make_events
from teto_ros.io import msgs
from teto_ros.motion.pipeline import TrackingPipeline

W, H = 64, 48
CFG = dict(n_events=1_000, mask_n_wide=100, mask_n_narrow=10, render_events=200, max_tracks=4,
           rate_hz=100.0)


def _packet_events(t0_ns, n=200, dt_ns=5_000):
    t = t0_ns + np.arange(n, dtype=np.int64) * dt_ns
    return make_events(np.arange(n) % W, (np.arange(n) // W) % H, np.arange(n) % 2, t)


def _pipe(**over):
    return TrackingPipeline(PipelineConfig.from_mapping({**CFG, **over}), width=W, height=H)


def test_a_jump_inside_a_packet_is_held_then_rejected():
    pipe = _pipe()
    for i in range(5):
        pipe.push_events(_packet_events(i * 1_000_000), W, H)
    ev = _packet_events(5 * 1_000_000)
    ev["t"][100:] += 20 * 10**9  # a corrupted time word: the second half jumps +20 s
    pipe.push_events(ev, W, H)
    pipe.push_events(_packet_events(6 * 1_000_000), W, H)  # the stream goes on: it was garbage
    f = pipe.faults()
    assert f["time_jump_rejected"] == 1 and f["events_rejected"] == 100
    assert pipe.events_in == 6 * 200 + 100 and int(pipe.buffer.t_last) < 10**9
    assert pipe.due_count() <= 2  # the +20 s never reached the clock


def test_two_jumps_inside_a_packet_are_garbage_at_once():
    pipe = _pipe()
    pipe.push_events(_packet_events(0), W, H)
    ev = _packet_events(1_000_000)
    ev["t"][50:100] += 50 * 10**9
    pipe.push_events(ev, W, H)
    assert pipe.faults()["time_jump_rejected"] == 1
    assert pipe.faults()["events_rejected"] == 150 and pipe.events_in == 250


def test_a_real_jump_inside_a_packet_is_confirmed_by_the_next():
    pipe = _pipe()
    pipe.push_events(_packet_events(0), W, H)
    ev = _packet_events(1_000_000)
    ev["t"][100:] += 5 * 10**9  # the sensor paused 5 s in the middle of this packet
    pipe.push_events(ev, W, H)
    pipe.push_events(_packet_events(int(ev["t"][-1]) + 5_000), W, H)
    assert pipe.events_in == 600 and "time_jump_rejected" not in pipe.faults()
    assert pipe.clock_resyncs == 1 and pipe.due_count() <= 2


def test_outputs_per_message_are_capped_and_yielded_one_at_a_time():
    pipe = _pipe(max_gap_s=100.0)  # a pause the clock does not re-synchronise
    cap = pipe.max_outputs_per_message()
    assert cap == 1000  # ceil(100 s x 100 Hz) + 1, bounded
    pipe.push_events(_packet_events(0), W, H)
    pipe.push_events(_packet_events(50 * 10**9), W, H)  # 50 s later: 5000 ticks due
    # ticks every 10 ms from 10 ms to 50.00 s: 5000 due, the oldest 4000 skipped
    assert pipe.skipped_outputs == 4000 and pipe.stats()["skipped_outputs"] == 4000
    assert pipe.faults()["outputs_capped"] == 1 and pipe.due_count() == cap
    it = pipe.iter_due(render=())
    first = next(it)  # computed when asked: the rest are still due, not collected
    assert pipe.due_count() == cap - 1 and first.t_sensor_ns == 40_010_000_000
    assert _pipe().max_outputs_per_message() == 101  # defaults: ceil(1 s x 100 Hz) + 1


def test_a_bogus_geometry_is_refused_with_a_fault():
    pipe = TrackingPipeline(PipelineConfig.from_mapping(CFG))
    enc = Evt3Encoder()
    for i in range(3):
        pay = enc.encode(_packet_events(i * 1_000_000))
        pipe.push_message(msgs.event_packet(pay, 65535, 65535, "evt3", seq=i))
    assert pipe.width is None and pipe.events_in == 0
    assert pipe.faults()["geometry_too_large"] == 3
    assert "65535x65535" in pipe.last_error and "max_width" in pipe.last_error
    pay = Evt3Encoder().encode(_packet_events(5_000_000))  # valid data afterwards is tracked
    pipe.push_message(msgs.event_packet(pay, W, H, "evt3", seq=3))
    assert pipe.width == W and pipe.events_in == 200


class _Est:
    """Stands in for an estimator; records close()."""

    events_only = False

    def __init__(self):
        self.closed = 0

    def close(self):
        self.closed += 1


def test_a_replaced_estimator_is_closed_at_once_when_idle():
    pipe = _pipe()
    made = []

    def make():
        made.append(_Est())
        return made[-1]

    pipe._make_estimator = make
    first = pipe._estimator = make()
    for n in (5, 6, 7, 8):  # four changes while no events arrive
        pipe.reconfigure(PipelineConfig.from_mapping({**CFG, "max_tracks": n}))
    assert [e.closed for e in made] == [1, 1, 1, 1, 0] and first.closed == 1
    assert pipe._retired == []
    pipe.close()
    assert made[-1].closed == 1


def test_a_replaced_estimator_in_use_is_closed_when_its_step_ends():
    pipe = _pipe()
    old = _Est()
    pipe._estimator, pipe._in_use = old, old
    pipe._make_estimator = _Est
    pipe.reconfigure(PipelineConfig.from_mapping({**CFG, "max_tracks": 3}))
    assert old.closed == 0 and pipe._retired == [old]  # mid-step: kept until it is done


def test_a_looped_stream_keeps_the_diagnostics_ok():
    from teto_ros.contract.diagnostics import DIAG_OK, DIAG_WARN, tracker_diagnostics

    pipe = _pipe()
    prev = None
    levels = []
    for loop in range(3):  # the same 30 ms replayed: seq and time go back each pass
        enc = Evt3Encoder()
        for i in range(30):
            pay = enc.encode(_packet_events(10**9 + i * 1_000_000))
            pipe.push_message(msgs.event_packet(pay, W, H, "evt3", seq=i, stamp_ns=i))
        level, message, _, prev = tracker_diagnostics(pipe.stats(), prev, 1.0)
        levels.append((level, message))
    assert pipe.time_resets == 2 and pipe.faults()["seq_reset"] == 2
    assert [lv for lv, _ in levels] == [DIAG_OK] * 3, levels
    assert "stream restarted (1x" in levels[1][1]
    pipe.push_message(msgs.event_packet(b"\x01", W, H, "evt3", seq=99))  # a real fault still warns
    assert tracker_diagnostics(pipe.stats(), prev, 1.0)[0] == DIAG_WARN


def test_a_lagging_live_worker_is_not_capped():
    """Ticks left behind by a slow worker are coalesced (dropped_outputs), not capped."""
    pipe = _pipe()  # 100 Hz, cap 101
    for i in range(3000):  # 3 s of 1 ms packets and no output taken: 300 ticks due
        pipe.push_events(_packet_events(i * 1_000_000, n=5, dt_ns=100_000), W, H)
    assert pipe.due_count() >= 299 and "outputs_capped" not in pipe.faults()
    assert pipe.skipped_outputs == 0
    out = pipe.process_latest(render=())
    assert out is not None and pipe.dropped_outputs >= 298 and pipe.due_count() == 0


def test_coalesced_ticks_without_events_are_not_dropped_outputs():
    """Issue 10 item 8: only due outputs whose period held events count as dropped; the ticks
    of a quiet stretch (or of event time pushed ahead by garbage) are ``empty_ticks``."""
    pipe = _pipe()  # 100 Hz: a tick every 10 ms
    for i in range(100):  # events 0 .. 100 ms
        pipe.push_events(_packet_events(i * 1_000_000, n=5, dt_ns=100_000), W, H)
    assert pipe.process_latest(render=()) is not None
    dropped0, empty0 = pipe.dropped_outputs, pipe.empty_ticks
    assert empty0 == 0  # every 10 ms period up to here held events
    # 500 ms without events (less than max_gap_s: no resync), then 30 ms of events
    for i in range(600, 630):
        pipe.push_events(_packet_events(i * 1_000_000, n=5, dt_ns=100_000), W, H)
    out = pipe.process_latest(render=())
    assert out is not None and out.t_sensor_ns == 620_000_000  # the newest of 53 due ticks
    # of the 52 older ones (100 .. 610 ms), the periods (t - 10 ms, t] of 100, 600 and 610 ms
    # held events, the 49 of 110 .. 590 ms none
    assert pipe.dropped_outputs - dropped0 == 3 and pipe.empty_ticks - empty0 == 49


def test_garbage_time_words_do_not_inflate_dropped_outputs():
    """A valid 1 ms evt3 stream with corrupted time words in every 10th packet, a live worker
    taking the newest output every 10 messages: dropped + computed outputs stay within the
    ticks of the real event time (it counted ~2.5x as many before, 222 dropped for 3 s)."""
    from teto_ros.sim.synthetic import SyntheticStream

    pipe = TrackingPipeline(PipelineConfig.from_mapping({**CFG, "rate_hz": 30.0}))
    stream = SyntheticStream(W, H, rate_eps=100_000, seed=1)
    rng = np.random.default_rng(0)
    outputs = 0
    for i in range(3000):  # 3 s
        pay = np.frombuffer(stream.next_packet().payload, np.uint8)
        if i % 10 == 5:
            w = pay.view("<u2").copy()
            k = rng.integers(0, len(w), max(1, len(w) // 8))
            w[k] = (rng.choice([0x6, 0x8], len(k)) << 12) | rng.integers(0, 4096, len(k))
            pay = w.view(np.uint8)
        pipe.push_message(msgs.event_packet(pay.tobytes(), W, H, "evt3", seq=i))
        if i % 10 == 0:
            outputs += pipe.process_latest(render=()) is not None
    assert outputs > 10 and pipe.faults()["time_jump_rejected"] > 0
    assert outputs + pipe.dropped_outputs <= 3 * 30 + 2, (outputs, pipe.dropped_outputs,
                                                          pipe.empty_ticks)


def test_two_publishers_on_the_event_topic_inflate_lost_messages_and_are_warned():
    """Why ``ros2 topic hz``'s run counted more lost packets than were sent (docs/benchmarks.md):
    two publishers of the same bag on one topic (two looping bag players, 1000 packets each,
    seq 0..999, half a bag apart), half of the packets lost on the way. Every switch from one
    publisher to the other reads as a seq gap up to their distance or as a seq_reset. The node
    counts the publishers and /diagnostics says what the counts then mean."""
    from teto_ros.contract.diagnostics import DIAG_OK, DIAG_WARN, tracker_diagnostics

    pipe = _pipe()
    enc = {0: Evt3Encoder(), 1: Evt3Encoder()}
    rng = np.random.default_rng(3)
    sent = received = 0
    for k in range(1000):
        for pub, seq in ((0, k), (1, (k + 500) % 1000)):
            pay = enc[pub].encode(_packet_events(10**9 * (pub + 1) + k * 1_000_000, n=10))
            sent += 1
            if rng.random() < 0.5:  # best effort under load: about half arrive
                continue
            received += 1
            pipe.push_message(msgs.event_packet(pay, W, H, "evt3", seq=seq))
    stats = pipe.stats()
    assert received < sent == 2000
    assert stats["lost_messages"] > sent, stats["lost_messages"]  # no loss count any more
    assert stats["faults"]["seq_reset"] > received // 4
    stats["event_publishers"] = 2
    level, message, vals, _ = tracker_diagnostics(stats, None, 1.0)
    assert level == DIAG_WARN
    assert ("2 publishers on the event topic: their seq numbers interleave, lost_messages and "
            "seq_reset count the switches (not losses)") in message
    assert ("event_publishers", 2) in vals
    # one publisher: no warning of its own, the value is reported
    one = _pipe()
    for k in range(50):
        one.push_message(msgs.event_packet(enc[0].encode(_packet_events(5 * 10**9 + k * 10**6,
                                                                        n=10)),
                                           W, H, "evt3", seq=k))
    stats = one.stats()
    stats["event_publishers"] = 1
    level, message, vals, _ = tracker_diagnostics(stats, None, 1.0)
    assert level == DIAG_OK and "publishers" not in message and ("event_publishers", 1) in vals
