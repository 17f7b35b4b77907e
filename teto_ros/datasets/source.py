"""A dataset sequence as a bag-like source: the topics and messages of :class:`BagReader`.

``teto track`` and the node's core read ``(topic, msgtype, t_ns, msg)`` from a bag. A dataset
reader hands its events (and images) to :class:`DatasetSource`, which streams them the same
way: events as ``event_camera_msgs/msg/EventPacket`` in the ``mono`` encoding (exact ns times,
``packet_ns`` of events per message, like a driver's 1 ms packets) on ``/event_camera/events``,
images as ``sensor_msgs/msg/Image`` ``rgb8`` on ``/camera/image``. Header stamps are the event
time in ns (ROS time = sensor time), so the pipeline's time sync maps one to the other with no
offset. Only one chunk of the dataset (one file, one interval) is in memory at a time.

``open_source(path)`` opens a bag or a dataset folder (``dataset:LAYOUT:PATH`` or a folder a
reader recognises) with one call; ``teto track`` uses it.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from teto_ros.events.codecs import encode_mono
from teto_ros.io import msgs
from teto_ros.io.bags import TopicInfo, UnknownTopicError

__all__ = ["DatasetError", "DatasetSource", "EVENT_TOPIC", "IMAGE_TOPIC", "open_source",
           "packetize", "read_lines"]

EVENT_TOPIC = "/event_camera/events"
IMAGE_TOPIC = "/camera/image"
EVENT_MSGTYPE = "event_camera_msgs/msg/EventPacket"
IMAGE_MSGTYPE = "sensor_msgs/msg/Image"
#: the drivers' default message period (../shared/docs/event_formats.md: about 1 ms)
DEFAULT_PACKET_NS = 1_000_000


class DatasetError(ValueError):
    """A dataset file or folder that cannot be read; the message names the file and the key."""


def read_lines(path: str | os.PathLike, error: type[Exception], what: str) -> list[str]:
    """The lines of a small text file of a data set, or ``error`` naming the file.

    Args:
        path: the file.
        error: the reader's error class.
        what: what the file holds (for the message).

    Returns:
        The lines.
    """
    try:
        return Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read {what} ({exc})") from None


def packetize(events: np.ndarray, packet_ns: int) -> list[np.ndarray]:
    """Split time-sorted events into views of ``packet_ns`` each (by ``t // packet_ns``).

    Args:
        events: EVENT_DTYPE array sorted by ``t``.
        packet_ns: the period of one packet in ns (> 0).

    Returns:
        The non-empty packets, in order (views into ``events``).
    """
    if events.shape[0] == 0:
        return []
    key = events["t"] // int(packet_ns)
    cuts = np.flatnonzero(key[1:] != key[:-1]) + 1
    return np.split(events, cuts)


class DatasetSource:
    """Bag-like reader over a dataset sequence (the parts of :class:`BagReader` the tools use).

    Args:
        path: the sequence folder (shown in messages).
        width: sensor width in pixels.
        height: sensor height in pixels.
        event_chunks: called once per :meth:`messages`; yields time-sorted EVENT_DTYPE arrays
            in stream order (one file or interval at a time).
        images: optional; called once per :meth:`messages`; yields ``(t_ns, (H, W, 3) uint8)``.
        span_ns: ``(first, last)`` event time, for the message-count estimate.
        n_images: number of images the ``images`` callable yields.
        packet_ns: event time per EventPacket.
        no_images_reason: without ``images``: why the sequence has no frames (named by the
            tools that need frames, e.g. ``teto train``'s import).
    """

    storage = "dataset"
    truncated = False
    is_ros1 = False

    def __init__(
        self,
        path: str | os.PathLike,
        width: int,
        height: int,
        event_chunks: Callable[[], Iterable[np.ndarray]],
        images: Callable[[], Iterable[tuple[int, np.ndarray]]] | None = None,
        span_ns: tuple[int, int] = (0, 0),
        n_images: int = 0,
        packet_ns: int = DEFAULT_PACKET_NS,
        no_images_reason: str | None = None,
    ) -> None:
        if packet_ns <= 0:
            raise DatasetError(f"{path}: packet_ns must be > 0, got {packet_ns}")
        self.path = Path(path)
        self.width = int(width)
        self.height = int(height)
        self.packet_ns = int(packet_ns)
        self._event_chunks = event_chunks
        self._images = images
        self.no_images_reason = None if images is not None else no_images_reason
        self.start_ns, self.end_ns = int(span_ns[0]), int(span_ns[1])
        self.duration_ns = self.end_ns - self.start_ns
        # the number of packets is known only after reading every file: an estimate (the
        # progress bar's total), one packet per period of the span
        n_ev = max(1, self.duration_ns // self.packet_ns + 1)
        self.topics = [TopicInfo(EVENT_TOPIC, EVENT_MSGTYPE, int(n_ev))]
        if images is not None and n_images:
            self.topics.append(TopicInfo(IMAGE_TOPIC, IMAGE_MSGTYPE, int(n_images)))
        self.message_count = sum(t.count for t in self.topics)

    def __enter__(self) -> DatasetSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Nothing is held open between messages (files are read one at a time)."""

    def topic(self, name: str) -> TopicInfo:
        """The :class:`TopicInfo` of ``name``; :class:`UnknownTopicError` otherwise."""
        for t in self.topics:
            if t.name == name:
                return t
        names = ", ".join(f"{t.name} [{t.msgtype}]" for t in self.topics)
        raise UnknownTopicError(f"{self.path}: no topic {name!r}; topics are: {names}")

    def read_report(self, read_counts: dict[str, int] | None = None) -> dict[str, Any]:
        """What a pass could not read (:meth:`BagReader.read_report`): nothing.

        Args:
            read_counts: ignored (a file that cannot be read raises instead).

        Returns:
            A complete report.
        """
        return {"complete": True, "truncated": False, "damage": [], "skipped_messages": {},
                "skip_reasons": {}, "missing_messages": {}}

    @property
    def event_topics(self) -> list[TopicInfo]:
        """The event topic (one)."""
        return [t for t in self.topics if t.is_event_topic]

    def _event_messages(self) -> Iterator[tuple[int, int, str, Any]]:
        seq = 0
        for chunk in self._event_chunks():
            for pkt in packetize(chunk, self.packet_ns):
                t0 = int(pkt["t"][0])
                msg = msgs.event_packet(encode_mono(pkt, t0), self.width, self.height,
                                        encoding="mono", seq=seq, time_base=t0, stamp_ns=t0)
                seq += 1
                yield t0, 1, EVENT_TOPIC, msg

    def _image_messages(self) -> Iterator[tuple[int, int, str, Any]]:
        for t, rgb in self._images():
            yield int(t), 0, IMAGE_TOPIC, msgs.image(rgb, "rgb8", stamp_ns=int(t))

    def messages(self, topics: Iterable[str] | str | None = None, start_ns: int | None = None,
                 stop_ns: int | None = None, on_error: str = "raise",
                 ) -> Iterator[tuple[str, str, int, Any]]:
        """Stream ``(topic, msgtype, t_ns, msg)`` in time order; ``start_ns`` <= t < ``stop_ns``.

        Args:
            topics: topic names to read (default: all).
            start_ns: first time to yield.
            stop_ns: stop before this time.
            on_error: accepted for :meth:`BagReader.messages` compatibility; a dataset
                file that cannot be read always raises.

        Returns:
            An iterator of ``(topic, msgtype, t_ns, msg)``; at equal times an image comes
            before the events.
        """
        if isinstance(topics, str):
            topics = [topics]
        wanted = {t.name for t in self.topics} if topics is None else set(topics)
        for name in wanted:
            self.topic(name)
        streams = []
        if EVENT_TOPIC in wanted:
            streams.append(self._event_messages())
        if IMAGE_TOPIC in wanted and self._images is not None:
            streams.append(self._image_messages())
        types = {EVENT_TOPIC: EVENT_MSGTYPE, IMAGE_TOPIC: IMAGE_MSGTYPE}
        for t, _, name, msg in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
            if start_ns is not None and t < start_ns:
                continue
            if stop_ns is not None and t >= stop_ns:
                break
            yield name, types[name], t, msg


def open_source(path: str | os.PathLike):
    """A bag (:func:`teto_ros.io.bags.open_bag`) or a dataset sequence as a bag-like source.

    Args:
        path: a bag, ``dataset:LAYOUT:FOLDER`` (LAYOUT one of :data:`teto_ros.datasets.LAYOUTS`),
            or a folder in a layout that a dataset reader recognises.

    Returns:
        A :class:`BagReader` or a :class:`DatasetSource` (both context managers with
        ``topics``, ``topic()``, ``event_topics`` and ``messages()``).
    """
    from teto_ros.datasets import detect_layout, open_dataset_source
    from teto_ros.io.bags import open_bag

    text = os.fspath(path)
    if text.startswith("dataset:"):
        _, layout, folder = (text.split(":", 2) + ["", ""])[:3]
        if not folder:
            raise DatasetError(f"{text}: expected dataset:LAYOUT:FOLDER")
        return open_dataset_source(folder, layout)
    p = Path(text)
    if p.is_dir() and not (p / "metadata.yaml").exists():
        layout = detect_layout(p)
        if layout is not None:
            return open_dataset_source(p, layout)
    return open_bag(p)
