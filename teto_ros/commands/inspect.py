"""``teto inspect BAG [--json] [--no-decode]``: what is in a bag.

Topics, types, message counts, offered QoS, duration; for event topics also the
encoding, sensor geometry, event count and rate and lost messages (seq gaps), by
decoding the topic with the StreamDecoder (``--no-decode`` reads only the message
headers: encoding, geometry, seq gaps).
"""

from __future__ import annotations

import datetime as _dt
import json
import sys
from typing import Any

from teto_ros.commands import partial
from teto_ros.io.bags import BagReader, open_bag

__all__ = ["register", "inspect_bag"]


def _qos_summary(profiles: list) -> str:
    if not profiles:
        return "-"
    q = profiles[0]
    hist = q.get("history", "?")
    depth = q.get("depth", "?")
    hist_s = f"{hist}({depth})" if hist == "keep_last" else str(hist)
    return f"{q.get('reliability', '?')}, {hist_s}, {q.get('durability', '?')}"


def _headers_only(reader: BagReader, topic: str) -> dict[str, Any]:
    """Encoding, geometry and seq gaps of an event topic without decoding payloads."""
    encodings: list[str] = []
    width = height = None
    lost = 0
    prev = None
    n = 0
    payload = 0
    for _t, _type, _tl, msg in reader.messages([topic], on_error="skip"):
        n += 1
        enc = getattr(msg, "encoding", "legacy_event_array")
        if enc not in encodings:
            encodings.append(enc)
        if width is None:
            width, height = int(msg.width), int(msg.height)
        seq = getattr(msg, "seq", None)
        if seq is not None:
            seq = int(seq)
            if prev is not None and seq > prev + 1:
                lost += seq - prev - 1
            prev = seq
        ev = getattr(msg, "events", None)
        payload += int(getattr(ev, "nbytes", 0) or 0)
    return {
        "messages": n,
        "encoding": encodings[0] if encodings else None,
        "encodings": encodings,
        "width": width,
        "height": height,
        "lost_messages": lost,
        "payload_bytes": payload,
    }


def inspect_bag(path, decode: bool = True) -> dict[str, Any]:
    """The dictionary printed by ``teto inspect --json``."""
    with open_bag(path) as reader:
        dur_s = reader.duration_ns * 1e-9
        topics = []
        read_counts: dict[str, int] = {}
        for t in reader.topics:
            entry: dict[str, Any] = {
                "name": t.name,
                "msgtype": t.msgtype,
                "count": t.count,
                "rate_hz": (t.count - 1) / dur_s if dur_s > 0 and t.count > 1 else None,
                "qos_profiles": t.qos_profiles,
                "is_event_topic": t.is_event_topic,
            }
            if t.is_event_topic and t.count:
                st = None
                if decode:
                    from teto_ros.commands.events import DecoderUnavailableError, event_stats

                    try:
                        st = event_stats(reader, topic=t.name)
                    except DecoderUnavailableError:
                        st = None  # fall back to headers only
                if st is not None:
                    ev = {
                        k: st[k]
                        for k in (
                            "encoding", "encodings", "width", "height", "events", "events_on",
                            "events_off",
                            "triggers_rising", "triggers_falling", "t_first_ns", "t_last_ns",
                            "event_span_ns",
                            "event_rate_hz", "lost_messages", "faults", "fault_count",
                            "payload_bytes",
                        )
                    }  # fmt: skip
                    read_counts[t.name] = st["messages"]
                else:
                    ev = _headers_only(reader, t.name)
                    read_counts[t.name] = ev.pop("messages")
                entry["events"] = ev
            topics.append(entry)
        return {
            "bag": str(reader.path),
            "storage": reader.storage,
            "size_bytes": _size(reader.path),
            "truncated": reader.truncated,
            "read": reader.read_report(read_counts),
            "messages": reader.message_count,
            "start_ns": reader.start_ns,
            "end_ns": reader.end_ns,
            "duration_ns": reader.duration_ns,
            "topics": topics,
        }


def _size(path) -> int:
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        return sum(f.stat().st_size for f in p.iterdir() if f.is_file())
    return p.stat().st_size


def _fmt_size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return str(n)


def fmt_rate(rate: float | None) -> str:
    """Event rate for people: ev/s, kev/s or Mev/s."""
    if not rate:
        return "-"
    if rate >= 1e6:
        return f"{rate / 1e6:.3f} Mev/s"
    if rate >= 1e3:
        return f"{rate / 1e3:.3f} kev/s"
    return f"{rate:.1f} ev/s"


def print_fields(rows, out) -> None:
    """Print ``label: value`` lines, the values aligned at column 11 (a longer label pushes
    its value right)."""
    for label, value in rows:
        print(f"{label + ':':<10} {value}", file=out)


def _fmt_time(ns: int) -> str:
    try:
        t = _dt.datetime.fromtimestamp(ns * 1e-9, tz=_dt.timezone.utc)
        return t.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"
    except (OverflowError, OSError, ValueError):
        return "?"


def _print_human(d: dict[str, Any], out) -> None:
    rows = [("Bag", d["bag"]),
            ("Storage", f"{d['storage']}  ({_fmt_size(d['size_bytes'])})"),
            ("Duration", f"{d['duration_ns'] * 1e-9:.6f} s"),
            ("Start", f"{_fmt_time(d['start_ns'])} ({d['start_ns']} ns)"),
            ("End", f"{_fmt_time(d['end_ns'])} ({d['end_ns']} ns)"),
            ("Messages", d["messages"])]
    if d.get("truncated"):
        rows.append(("WARNING", "a storage file has a damaged tail (interrupted recording?); "
                                "read up to it"))
    print_fields(rows, out)
    print("Topics:", file=out)
    for t in d["topics"]:
        rate = f", {t['rate_hz']:.1f} Hz" if t["rate_hz"] else ""
        print(f"  {t['name']}  [{t['msgtype']}]  {t['count']} msgs{rate}  QoS: "
              f"{_qos_summary(t['qos_profiles'])}", file=out)
        ev = t.get("events")
        if ev:
            encs = ", ".join(ev.get("encodings") or []) or "-"
            print(f"      encoding {encs}, geometry {ev['width']}x{ev['height']}, lost messages "
                  f"{ev['lost_messages']}", file=out)
            if "events" in ev:
                rate_s = fmt_rate(ev.get("event_rate_hz"))
                print(
                    f"      events {ev['events']} (ON {ev['events_on']}, OFF {ev['events_off']}), "
                    f"rate {rate_s}, triggers {ev['triggers_rising']} rising / "
                    f"{ev['triggers_falling']} falling, faults {ev['faults'] or 'none'}",
                    file=out,
                )


def _cmd(args) -> int:
    d = inspect_bag(args.bag, decode=not args.no_decode)
    if args.json:
        print(json.dumps(d))
    else:
        _print_human(d, sys.stdout)
    sys.stdout.flush()
    # inspect describes what is there: damage is reported, never an error
    return partial.finish(d["read"], True, "inspect")


def register(sub) -> None:
    """Add the ``inspect`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser("inspect", help="list the topics of a bag; event topics: encoding, "
                                       "geometry, rate, losses")
    p.add_argument("bag", help="bag directory, .db3, .mcap or ROS 1 .bag")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-decode", action="store_true",
                   help="do not decode event payloads (faster)")
    p.set_defaults(func=_cmd)
