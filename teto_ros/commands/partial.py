"""Damaged inputs in the ``teto`` commands: one report, one warning format, one exit rule.

A command that reads a bag streams it with ``reader.messages(..., on_error="skip")`` and
then calls :func:`finish`: what could not be read (a cut-off or corrupt storage file,
messages that do not deserialise, messages ``metadata.yaml`` promises but the files lack)
goes to stderr as ``warning:`` lines and into the JSON as ``"read"``. A command that
promises a complete result exits with :data:`EXIT_INCOMPLETE` then, unless the user passed
``--allow-partial``.
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["EXIT_INCOMPLETE", "add_allow_partial", "warnings_for", "fault_warning", "finish"]

#: exit status of a command whose input was damaged (without ``--allow-partial``)
EXIT_INCOMPLETE = 3


def add_allow_partial(parser) -> None:
    """Add ``--allow-partial`` to an argparse parser.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument(
        "--allow-partial", action="store_true",
        help=f"exit 0 when part of the bag is unreadable (default: warn and exit "
             f"{EXIT_INCOMPLETE}); what was skipped is reported either way")


def warnings_for(report: dict[str, Any]) -> list[str]:
    """One line per problem in a :meth:`BagReader.read_report` dictionary.

    Args:
        report: the dictionary from ``reader.read_report(...)``.

    Returns:
        Lines without the ``warning:`` prefix (empty when the read was complete).
    """
    lines = []
    for d in report.get("damage", []):
        where = ""
        if d.get("offset") is not None:
            where = f" at byte {d['offset']} ({d['bytes_unread']} bytes unread)"
        lines.append(f"{d['file']}: {d['reason']}{where}; {d['messages_read']} messages "
                     "read before it")
    for topic, n in report.get("skipped_messages", {}).items():
        why = report.get("skip_reasons", {}).get(topic, "")
        lines.append(f"{topic}: skipped {n} message(s) that do not deserialise (first: {why})")
    for topic, n in report.get("missing_messages", {}).items():
        lines.append(f"{topic}: {n} message(s) listed in metadata.yaml were not found")
    return lines


#: what a decoder fault kind means for the user's numbers
_FAULT_MEANING = {
    "reinit": "encoding or geometry changed: decoder state restarted, words until the next "
              "time words dropped",
    "encoding_switch": "the stream switched back to an encoding or geometry seen before; "
                       "its decoder state was kept, no events lost",
    "geometry_too_large": "messages claiming a sensor beyond max_width x max_height were "
                          "refused (their events dropped)",
    "unsynced_words": "words dropped while waiting for time words",
    "time_backwards": "event times went back",
    "seq_reset": "seq went back (publisher restart or bag loop)",
    "bad_message": "messages unusable",
    "out_of_bounds": "events outside the sensor dropped",
}


def fault_warning(faults: dict[str, int]) -> str | None:
    """One line summing up decoder / pipeline faults, or None when there are none.

    Args:
        faults: fault kind -> count (``lost_messages`` is reported elsewhere and left out).

    Returns:
        ``"faults: reinit 299 (meaning), ..."`` or None.
    """
    items = [(k, int(v)) for k, v in sorted(faults.items()) if v and k != "lost_messages"]
    if not items:
        return None
    parts = [f"{k} {v}" + (f" ({_FAULT_MEANING[k]})" if k in _FAULT_MEANING else "")
             for k, v in items]
    return "faults in the event stream: " + ", ".join(parts)


def finish(report: dict[str, Any], allow_partial: bool, command: str, stream=None,
           faults: dict[str, int] | None = None) -> int:
    """Print the warnings of ``report`` on stderr and return the exit status.

    Args:
        report: a :meth:`BagReader.read_report` dictionary.
        allow_partial: the user passed ``--allow-partial``.
        command: the command's name for the messages (``"events stats"``).
        stream: where to print (default ``sys.stderr``).
        faults: decoder / pipeline faults, warned about in one line (never an error: the
            input was read completely, its content is damaged).

    Returns:
        0 when the read was complete or partial results are allowed, else
        :data:`EXIT_INCOMPLETE`.
    """
    out = sys.stderr if stream is None else stream
    lines = warnings_for(report)
    fw = fault_warning(faults or {})
    if fw is not None:
        print(f"teto {command}: warning: {fw}", file=out)
    for line in lines:
        print(f"teto {command}: warning: {line}", file=out)
    if report.get("complete", True):
        return 0
    if not lines:
        print(f"teto {command}: warning: part of the input could not be read", file=out)
    if allow_partial:
        return 0
    print(f"teto {command}: error: the input is incomplete (see the warnings); pass "
          f"--allow-partial to accept the partial result", file=out)
    return EXIT_INCOMPLETE
