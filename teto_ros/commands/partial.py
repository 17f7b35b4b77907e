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

__all__ = ["EXIT_INCOMPLETE", "add_allow_partial", "warnings_for", "finish"]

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


def finish(report: dict[str, Any], allow_partial: bool, command: str, stream=None) -> int:
    """Print the warnings of ``report`` on stderr and return the exit status.

    Args:
        report: a :meth:`BagReader.read_report` dictionary.
        allow_partial: the user passed ``--allow-partial``.
        command: the command's name for the messages (``"events stats"``).
        stream: where to print (default ``sys.stderr``).

    Returns:
        0 when the read was complete or partial results are allowed, else
        :data:`EXIT_INCOMPLETE`.
    """
    out = sys.stderr if stream is None else stream
    lines = warnings_for(report)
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
