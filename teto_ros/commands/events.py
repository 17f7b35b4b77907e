"""``teto events stats BAG [--topic T] [--json]``: decode an event topic and print totals.

The totals are exact (Python ints), so they can be compared with the upstream codec
test suites: ``sum_t_ns`` is the exact sum of all CD event times in ns (also given modulo
2**64, as C++ test suites accumulate in uint64).
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from typing import Any

import numpy as np

from teto_ros.commands import partial
from teto_ros.io.bags import BagReader, open_bag, pick_event_topic

__all__ = ["register", "EventStats", "event_stats", "pick_event_topic"]

_MASK32 = np.int64(0xFFFFFFFF)
#: a step between consecutive events larger than this forward, or ``JUMP_BACK_NS`` back, is a
#: discontinuity (a restart, a corrupted time word): it counts in ``time_jumps``, not in
#: ``active_span_ns``; backward as the pipeline's backward_reset_ms, forward long enough
#: that a quiet scene is not cut out
JUMP_FORWARD_NS = 10_000_000_000
JUMP_BACK_NS = 10_000_000


def _exact_sum_i64(a: np.ndarray) -> int:
    """Exact Python-int sum of an int64 array (no overflow), vectorised."""
    if a.size == 0:
        return 0
    a = np.asarray(a, dtype=np.int64)
    hi = (a >> 32).sum(dtype=np.int64)  # |hi| < 2**31: safe for < 2**32 elements
    lo = (a & _MASK32).astype(np.uint64).sum(dtype=np.uint64)  # < 2**32 each
    return int(hi) * (1 << 32) + int(lo)


class EventStats:
    """Accumulates exact statistics over decoded messages of one event topic."""

    def __init__(self) -> None:
        self.messages = 0
        self.encodings: list[str] = []
        self.width: int | None = None
        self.height: int | None = None
        self.events_on = 0
        self.events_off = 0
        self.sum_x = 0
        self.sum_y = 0
        self.sum_t_ns = 0
        self.t_first_ns: int | None = None
        self.t_last_ns: int | None = None
        self.triggers_rising = 0
        self.triggers_falling = 0
        self.sum_trigger_t_ns = 0
        self.sum_trigger_channel = 0
        self.faults: Counter = Counter()
        self.t_min_ns: int | None = None
        self.t_max_ns: int | None = None
        self.active_span_ns = 0
        self.time_jumps = 0
        self.t_log_first_ns: int | None = None
        self.t_log_last_ns: int | None = None
        self.payload_bytes = 0

    def add_message(self, msg: Any, t_log_ns: int | None = None) -> None:
        self.messages += 1
        enc = getattr(msg, "encoding", None)
        if enc is None:
            enc = "legacy_event_array"
        if not self.encodings or self.encodings[-1] != enc:
            if enc not in self.encodings:
                self.encodings.append(enc)
        if self.width is None:
            self.width = int(getattr(msg, "width", 0))
            self.height = int(getattr(msg, "height", 0))
        ev = getattr(msg, "events", None)
        if isinstance(ev, np.ndarray):
            self.payload_bytes += ev.nbytes
        if t_log_ns is not None:
            if self.t_log_first_ns is None:
                self.t_log_first_ns = t_log_ns
            self.t_log_last_ns = t_log_ns

    def add_decoded(self, events: np.ndarray, triggers: np.ndarray, faults=None) -> None:
        n = int(events.shape[0])
        if n:
            on = int(np.count_nonzero(events["polarity"]))
            self.events_on += on
            self.events_off += n - on
            self.sum_x += int(events["x"].sum(dtype=np.int64))
            self.sum_y += int(events["y"].sum(dtype=np.int64))
            self.sum_t_ns += _exact_sum_i64(events["t"])
            t = events["t"]
            self._steps(t)
            if self.t_first_ns is None:
                self.t_first_ns = int(t[0])
            self.t_last_ns = int(t[-1])
        m = int(triggers.shape[0])
        if m:
            rising = int(np.count_nonzero(triggers["edge"]))
            self.triggers_rising += rising
            self.triggers_falling += m - rising
            self.sum_trigger_t_ns += _exact_sum_i64(triggers["t"])
            self.sum_trigger_channel += int(triggers["channel"].sum(dtype=np.int64))
        if faults:
            self.faults.update({k: int(v) for k, v in dict(faults).items() if v})

    def _steps(self, t: np.ndarray) -> None:
        """Time range, active span and discontinuities of one message's event times."""
        lo, hi = int(t.min()), int(t.max())
        self.t_min_ns = lo if self.t_min_ns is None else min(lo, self.t_min_ns)
        self.t_max_ns = hi if self.t_max_ns is None else max(hi, self.t_max_ns)
        steps = np.diff(t)
        if self.t_last_ns is not None:
            steps = np.concatenate(([int(t[0]) - self.t_last_ns], steps))
        ok = (steps >= 0) & (steps <= JUMP_FORWARD_NS)
        self.active_span_ns += int(steps[ok].sum(dtype=np.int64))
        self.time_jumps += int(np.count_nonzero((steps > JUMP_FORWARD_NS)
                                                | (steps < -JUMP_BACK_NS)))

    def as_dict(self, lost_messages: int = 0) -> dict[str, Any]:
        """The totals as the JSON dictionary of ``teto events stats``.

        Args:
            lost_messages: the decoder's count of seq gaps.

        Returns:
            Counts, exact sums, times and faults; ``event_span_ns`` is the active span (the
            sum of the steps between consecutive events, discontinuities left out: see
            ``time_jumps``), ``event_rate_hz`` events per second of it.
        """
        faults = {k: v for k, v in sorted(self.faults.items()) if k != "lost_messages"}
        n = self.events_on + self.events_off
        span = None
        if self.t_first_ns is not None and self.t_last_ns is not None:
            span = self.active_span_ns
        return {
            "messages": self.messages,
            "encoding": self.encodings[0] if len(self.encodings) == 1
            else (self.encodings or [None])[0],
            "encodings": list(self.encodings),
            "width": self.width,
            "height": self.height,
            "events": n,
            "events_on": self.events_on,
            "events_off": self.events_off,
            "triggers_rising": self.triggers_rising,
            "triggers_falling": self.triggers_falling,
            "sum_x": self.sum_x,
            "sum_y": self.sum_y,
            "sum_t_ns": self.sum_t_ns,
            "sum_t_ns_mod_2_64": self.sum_t_ns % (1 << 64),
            "sum_trigger_t_ns": self.sum_trigger_t_ns,
            "sum_trigger_channel": self.sum_trigger_channel,
            "t_first_ns": self.t_first_ns,
            "t_last_ns": self.t_last_ns,
            "event_span_ns": span,
            "event_rate_hz": (n / (span * 1e-9)) if span else None,
            "t_min_ns": self.t_min_ns,
            "t_max_ns": self.t_max_ns,
            "time_jumps": self.time_jumps,
            "lost_messages": int(lost_messages),
            "faults": faults,
            "fault_count": int(sum(faults.values())),
            "payload_bytes": self.payload_bytes,
            "t_log_first_ns": self.t_log_first_ns,
            "t_log_last_ns": self.t_log_last_ns,
        }


class DecoderUnavailableError(ValueError):
    """teto_ros.events.codecs could not be imported."""


def _make_stream_decoder():
    try:
        from teto_ros.events.codecs import StreamDecoder
    except ImportError as exc:  # the codecs module is written in parallel
        raise DecoderUnavailableError("teto_ros.events.codecs.StreamDecoder is not available "
                                      f"({exc})") from exc
    return StreamDecoder()


def _seq_gaps(prev: int | None, seq: int) -> int:
    if prev is None or seq <= prev:
        return 0
    return seq - prev - 1


def event_stats(
    bag,
    topic: str | None = None,
    start_ns: int | None = None,
    stop_ns: int | None = None,
    max_messages: int | None = None,
) -> dict[str, Any]:
    """Decode one event topic of ``bag`` (path or open :class:`BagReader`) with the StreamDecoder.

    Returns the dictionary printed by ``teto events stats --json`` (see module doc), with
    ``topic``, ``msgtype`` and ``bag`` added.
    """
    own = not isinstance(bag, BagReader)
    reader = open_bag(bag) if own else bag
    try:
        info = pick_event_topic(reader, topic)
        decoder = _make_stream_decoder()
        stats = EventStats()
        seq_prev = None
        my_lost = 0
        stream = reader.messages([info.name], start_ns, stop_ns, on_error="skip")
        for _topic, _type, t_log, msg in stream:
            stats.add_message(msg, t_log)
            seq = getattr(msg, "seq", None)
            if seq is not None:
                my_lost += _seq_gaps(seq_prev, int(seq))
                seq_prev = int(seq)
            decoded = decoder.decode_message(msg)
            if decoded is not None:
                stats.add_decoded(decoded.events, decoded.triggers,
                                  getattr(decoded, "faults", None))
            if max_messages is not None and stats.messages >= max_messages:
                break
        lost = getattr(decoder, "lost_messages", None)
        if lost is None:
            lost = stats.faults.get("lost_messages", my_lost)
        out = stats.as_dict(lost_messages=int(lost))
        out.update({"bag": str(reader.path), "topic": info.name, "msgtype": info.msgtype})
        read_counts = None if max_messages is not None else {info.name: stats.messages}
        out["read"] = reader.read_report(read_counts)
        return out
    finally:
        if own:
            reader.close()


def _print_human(d: dict[str, Any], out) -> None:
    from teto_ros.commands.inspect import fmt_rate, print_fields

    print_fields([
        ("bag", d["bag"]),
        ("topic", f"{d['topic']} [{d['msgtype']}]"),
        ("messages", f"{d['messages']}  (lost {d['lost_messages']})"),
        ("encoding", f"{', '.join(d['encodings']) or '-'}   geometry: {d['width']}x{d['height']}"),
        ("events", f"{d['events']}  (ON {d['events_on']}, OFF {d['events_off']})"),
        ("triggers", f"rising {d['triggers_rising']}, falling {d['triggers_falling']}"),
        ("sum x/y", f"{d['sum_x']} / {d['sum_y']}"),
        ("sum t ns", f"{d['sum_t_ns']}  (mod 2^64: {d['sum_t_ns_mod_2_64']})"),
        ("t first/last ns", f"{d['t_first_ns']} / {d['t_last_ns']}"),
        ("event rate", fmt_rate(d["event_rate_hz"])),
        ("faults", d["faults"] or "none"),
    ], out)


def _cmd_stats(args) -> int:
    d = event_stats(args.bag, topic=args.topic, max_messages=args.max_messages)
    if args.json:
        print(json.dumps(d, sort_keys=False))
    else:
        _print_human(d, sys.stdout)
    sys.stdout.flush()
    return partial.finish(d["read"], args.allow_partial, "events stats", faults=d["faults"])


def register(sub) -> None:
    """Add the ``events`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser("events", help="event-stream tools")
    ev = p.add_subparsers(dest="events_command", metavar="ACTION", required=True)
    s = ev.add_parser("stats", help="decode an event topic of a bag and print exact totals")
    s.add_argument("bag", help="bag directory, .db3, .mcap or ROS 1 .bag")
    s.add_argument("--topic", default=None, help="event topic (default: the only event topic)")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--max-messages", type=int, default=None, help="stop after this many messages")
    partial.add_allow_partial(s)
    s.set_defaults(func=_cmd_stats)
