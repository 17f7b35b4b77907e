"""Decoders on damaged streams: restarts and corrupted time words are never read as clock
rollovers, time arithmetic never wraps (issue 10, item 6)."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.events.codecs import Evt3Decoder, Evt3Encoder, StreamDecoder
from teto_ros.events.reference import Evt3ReferenceDecoder
from teto_ros.events.types import make_events
from teto_ros.io import msgs

pytestmark = pytest.mark.usefixtures("decode_backend")


def words(*ws) -> bytes:
    return np.array(ws, "<u2").tobytes()


def TH(v):
    return 0x8000 | v


def TL(v):
    return 0x6000 | v


def AX(x, p=1):
    return 0x2000 | (p << 11) | x


AY = 0x0000 | 1


def test_time_high_dropping_less_than_half_the_range_is_no_rollover():
    for drop in (11, 100, 2047):
        d, ref = Evt3Decoder(64, 64), Evt3ReferenceDecoder(64, 64)
        pay = words(TH(3000), TL(5), AY, AX(1), TH(3000 - drop), AX(2))
        out, r = d.decode(pay), ref.decode(pay)
        assert out.events["t"].tolist() == r.events["t"].tolist() == [
            ((3000 << 12) + 5) * 1000, (((3000 - drop) << 12) + 5) * 1000]
        assert out.faults["time_backwards"] == r.faults["time_backwards"] == 1
    d = Evt3Decoder(64, 64)  # a drop of 2048 or more is a rollover (wrapped step <= 2048)
    out = d.decode(words(TH(3000), TL(5), AY, AX(1), TH(3000 - 2048), AX(2)))
    assert out.events["t"].tolist()[1] == ((1 << 24) + ((3000 - 2048) << 12) + 5) * 1000
    assert out.faults["time_backwards"] == 0


def _stream(n_packets, restart_every):
    """1 ms evt3 packets of 0.3 s data whose sensor clock restarts every ``restart_every``."""
    pk = []
    per = 200
    enc = Evt3Encoder()
    for i in range(n_packets):
        if i % restart_every == 0:
            enc = Evt3Encoder()
        j = i % restart_every
        t = (j * 1_000_000 + np.arange(per) * 5_000).astype(np.int64)
        pk.append(enc.encode(make_events(np.arange(per) % 64, np.arange(per) % 48,
                                         np.arange(per) % 2, t)))
    return pk


def test_restarting_sensor_clock_counts_faults_and_no_rollovers():
    sd = StreamDecoder()
    t_max = 0
    for i, p in enumerate(_stream(300, 50)):
        out = sd.decode_message(msgs.event_packet(p, 64, 48, "evt3", seq=i))
        if out.events.shape[0]:
            t_max = max(t_max, int(out.events["t"].max()))
    assert sd.decoder.rollovers == 0
    assert t_max < 50_000_000  # every segment is 50 ms of sensor time (was 84 s)
    assert sd.faults["time_backwards"] == 5  # one per restart


def test_time_base_near_the_int64_limit_is_a_bad_message_not_a_wrap():
    ev = make_events([1, 2], [1, 1], [1, 0], [0, 1000])
    from teto_ros.events.codecs import encode_libcaer
    for tb in ((1 << 63) - 1000, 1 << 62, (1 << 64) - 1):
        sd = StreamDecoder()
        msg = msgs.event_packet(encode_libcaer(ev, 0), 64, 48, "libcaer", time_base=tb)
        out = sd.decode_message(msg)
        assert out.events.shape[0] == 0 and sd.faults["bad_message"] == 1
    sd = StreamDecoder()  # the largest accepted time base decodes without wrapping
    tb = (1 << 62) - 1
    out = sd.decode_message(msgs.event_packet(encode_libcaer(ev, 0), 64, 48, "libcaer",
                                              time_base=tb))
    assert out.events["t"].tolist() == [tb, tb + 1000]


def test_events_stats_span_of_a_restarting_stream(tmp_path, capsys):
    import json

    from teto_ros import cli
    from teto_ros.io.bags import BagWriter

    bag = tmp_path / "b"
    with BagWriter(bag) as w:
        w.add_topic("/ev", "event_camera_msgs/msg/EventPacket")
        for i, p in enumerate(_stream(300, 50)):
            w.write("/ev", 10**18 + i * 10**6,
                    msgs.event_packet(p, 64, 48, "evt3", seq=i, store=w.typestore))
    assert cli.main(["events", "stats", str(bag), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["time_jumps"] == 5 and d["faults"]["time_backwards"] == 5
    # six 50 ms segments of 200 events 5 us apart per 1 ms packet: 0.3 s minus the steps
    # left out at the restarts (was 84 s)
    assert d["event_span_ns"] == 6 * (50 * 1_000_000 - 1_000_000 + 199 * 5_000)
    assert d["event_rate_hz"] == pytest.approx(d["events"] / (d["event_span_ns"] * 1e-9))
    assert d["t_min_ns"] == 0 and d["t_max_ns"] == 49_000_000 + 199 * 5_000


def test_a_huge_seq_step_is_one_seq_jump_not_2_64_lost_messages():
    from teto_ros.events.codecs import MAX_SEQ_GAP

    sd = StreamDecoder()
    pk = _stream(4, 50)
    for seq, p in zip((0, (1 << 64) - 1, 5, 6 + MAX_SEQ_GAP), pk):
        sd.decode_message(msgs.event_packet(p, 64, 48, "evt3", seq=seq))
    # 0 -> 2^64-1: a jump; -> 5: back to the old numbering, the jumped one was seq 1, so 2, 3
    # and 4 are lost (no reset); -> 5 + 1 + MAX_SEQ_GAP: MAX_SEQ_GAP lost (the limit)
    assert sd.faults["seq_jump"] == 1 and "seq_reset" not in sd.faults
    assert sd.lost_messages == 3 + MAX_SEQ_GAP
    # a renumbering (the new numbering goes on) is one jump, no loss, no reset either
    sd = StreamDecoder()
    for seq, p in zip((7, 1 << 40, (1 << 40) + 1, (1 << 40) + 2), _stream(4, 50)):
        sd.decode_message(msgs.event_packet(p, 64, 48, "evt3", seq=seq))
    assert dict(sd.faults) == {"seq_jump": 1} and sd.lost_messages == 0


def test_one_corrupt_seq_loses_no_event():
    """One message's seq overwritten with 2^64 - 1 in a stateful evt3 stream whose packets do
    not start with time words: every event is decoded, as without the corruption (the jump
    used to resync the decoder and the return a restart: ~5 000 events of 2 packets lost)."""
    pk = _stream(6, 50)
    clean, bad = StreamDecoder(), StreamDecoder()
    for i, p in enumerate(pk):
        clean.decode_message(msgs.event_packet(p, 64, 48, "evt3", seq=i))
        bad.decode_message(msgs.event_packet(p, 64, 48, "evt3",
                                             seq=(1 << 64) - 1 if i == 3 else i))
    assert bad.events_total == clean.events_total == 6 * 200
    assert dict(bad.faults) == {"seq_jump": 1} and bad.lost_messages == 0
