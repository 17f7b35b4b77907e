"""Reading and writing ROS bags without a ROS install.

Reading (:func:`open_bag`) accepts

- a rosbag2 directory (``metadata.yaml`` + ``*.db3`` / ``*.mcap``), including directories
  whose ``metadata.yaml`` has an empty or unknown storage identifier, or none at all
  (the storage files are then found by their suffix);
- a single ``.db3`` (rosbag2 sqlite3, any schema version) or ``.mcap`` file; MCAP
  schemas may be ``ros2msg`` or ``ros2idl`` (read with ``mcap.reader.make_reader`` and
  deserialised with our own typestore, which also covers old bags that store no
  definitions at all);
- a ROS 1 ``.bag``.

Everything streams: no call loads a whole bag. Messages come in log-time order as
``(topic, msgtype, t_log_ns, msg)`` with rosbags dataclasses (attribute access like rclpy;
``uint8[]`` fields are numpy arrays).

Writing (:class:`BagWriter`) produces rosbag2 MCAP (default) or sqlite3 bags with full
message definitions (``ros2msg``) and offered QoS profiles in the format rosbag2 uses
(metadata version 8, read by Humble .. Kilted ``ros2 bag``), or ROS 1 bags. Bags are
written atomically: into ``<path>.tmp-<pid>-XXXX`` beside the target, renamed on close,
removed on error (and by the next writer of the same path if the process was killed).
"""

from __future__ import annotations

import heapq
import os
import shutil
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from teto_ros.io.atomic import make_temp_dir
from teto_ros.io.typestore import (
    TypeRegistrationError,
    Typestore,
    get_typestore,
    is_event_msgtype,
    normalize_msgtype,
    register_definition,
    register_from_ament,
)

__all__ = [
    "BagError",
    "BagFormatError",
    "UnknownTopicError",
    "UnknownTypeError",
    "BagWriteError",
    "TopicInfo",
    "BagReader",
    "BagWriter",
    "open_bag",
    "QOS_PRESETS",
    "qos_profile",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
ROS1_MAGIC = b"#ROSBAG V2.0\n"


# --------------------------------------------------------------------------- errors


class BagError(ValueError):
    """A bag could not be read or written; the message names the bag and what failed."""


class BagFormatError(BagError):
    """The path is not a readable bag (corrupt, truncated, unknown format)."""


class UnknownTopicError(BagError):
    """A requested topic is not in the bag."""


class UnknownTypeError(BagError):
    """A message type has no definition in the bag nor in the typestore."""


class BagWriteError(BagError):
    """Writing a bag failed (bad arguments, unserialisable message, target exists)."""


# --------------------------------------------------------------------------- QoS

_INF = {"sec": 0, "nsec": 0}  # rmw "unspecified" = default (infinite) for deadline etc.

QOS_PRESETS: dict[str, dict[str, Any]] = {
    # what the event-camera drivers offer
    "sensor": {"history": "keep_last", "depth": 1000, "reliability": "best_effort",
               "durability": "volatile"},
    "reliable": {"history": "keep_last", "depth": 10, "reliability": "reliable",
                 "durability": "volatile"},
    # latched (tf_static-like)
    "static": {"history": "keep_last", "depth": 1, "reliability": "reliable",
               "durability": "transient_local"},
}


def qos_profile(qos: str | dict | None = "sensor") -> dict[str, Any]:
    """A complete QoS dict (rosbag2 fields, lower-case enum
    names) from a preset or a partial dict."""
    if qos is None:
        qos = "reliable"
    if isinstance(qos, str):
        if qos not in QOS_PRESETS:
            raise BagWriteError(f"unknown QoS preset {qos!r}; expected one of "
                                f"{sorted(QOS_PRESETS)} or a dict")
        base = dict(QOS_PRESETS[qos])
    elif isinstance(qos, dict):
        unknown = set(qos) - {
            "history", "depth", "reliability", "durability", "deadline", "lifespan",
            "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions",
        }  # fmt: skip
        if unknown:
            raise BagWriteError(f"unknown QoS field(s) {sorted(unknown)}")
        base = dict(QOS_PRESETS["reliable"])
        base.update(qos)
    else:
        raise BagWriteError(f"QoS must be a preset name or a dict, got {type(qos).__name__}")
    out = {
        "history": str(base["history"]).lower(),
        "depth": int(base["depth"]),
        "reliability": str(base["reliability"]).lower(),
        "durability": str(base["durability"]).lower(),
        "deadline": dict(base.get("deadline", _INF)),
        "lifespan": dict(base.get("lifespan", _INF)),
        "liveliness": str(base.get("liveliness", "automatic")).lower(),
        "liveliness_lease_duration": dict(base.get("liveliness_lease_duration", _INF)),
        "avoid_ros_namespace_conventions": bool(
            base.get("avoid_ros_namespace_conventions", False)),
    }
    return out


def _qos_to_rosbags(d: dict[str, Any]):
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                    QosTime)

    def enum(cls, value, what):
        if isinstance(value, int):
            return cls(value)
        try:
            return cls.__members__[str(value).upper()]
        except KeyError:
            raise BagWriteError(f"invalid QoS {what} {value!r}; expected one of "
                                f"{[m.lower() for m in cls.__members__]}")

    return Qos(
        enum(QosHistory, d["history"], "history"),
        d["depth"],
        enum(QosReliability, d["reliability"], "reliability"),
        enum(QosDurability, d["durability"], "durability"),
        QosTime(d["deadline"]["sec"], d["deadline"]["nsec"]),
        QosTime(d["lifespan"]["sec"], d["lifespan"]["nsec"]),
        enum(QosLiveliness, d["liveliness"], "liveliness"),
        QosTime(d["liveliness_lease_duration"]["sec"], d["liveliness_lease_duration"]["nsec"]),
        d["avoid_ros_namespace_conventions"],
    )


def _qos_from_rosbags(q) -> dict[str, Any]:
    return {
        "history": q.history.name.lower(),
        "depth": int(q.depth),
        "reliability": q.reliability.name.lower(),
        "durability": q.durability.name.lower(),
        "deadline": {"sec": q.deadline.sec, "nsec": q.deadline.nsec},
        "lifespan": {"sec": q.lifespan.sec, "nsec": q.lifespan.nsec},
        "liveliness": q.liveliness.name.lower(),
        "liveliness_lease_duration": {"sec": q.liveliness_lease_duration.sec,
                                      "nsec": q.liveliness_lease_duration.nsec},
        "avoid_ros_namespace_conventions": bool(q.avoid_ros_namespace_conventions),
    }


def _parse_qos_text(text: Any) -> list[dict[str, Any]]:
    """offered_qos_profiles as stored by rosbag2 (YAML string or list; int or name enums)."""
    if not text:
        return []
    try:
        from rosbags.rosbag2.metadata import parse_qos

        return [_qos_from_rosbags(q) for q in parse_qos(text)]
    except Exception:
        return []


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag. ``qos_profiles``: list of dicts (see :func:`qos_profile`)."""

    name: str
    msgtype: str
    count: int
    qos_profiles: list = field(default_factory=list, compare=False)

    @property
    def is_event_topic(self) -> bool:
        return is_event_msgtype(self.msgtype)


@dataclass
class _Conn:
    """One (topic, type) stream in one storage file."""

    topic: str
    msgtype: str
    count: int
    qos: list
    msgdef: str = ""
    msgdef_fmt: str = ""
    handle: Any = None  # backend-specific


class _CappedFile:
    """A binary file whose ``read(n)`` never asks for more than what is left.

    A corrupted MCAP record length (up to 2^64) made the reader allocate that much before
    reading the few bytes there are (142 MB for a 229 KB file in the fuzz corpus).
    """

    def __init__(self, path: Path):
        self._fh = open(path, "rb")
        self._size = os.fstat(self._fh.fileno()).st_size

    def read(self, n: int = -1) -> bytes:
        left = max(0, self._size - self._fh.tell())
        return self._fh.read(left if n is None or n < 0 else min(n, left))

    def __getattr__(self, name: str):
        return getattr(self._fh, name)


class _McapSource:
    """One .mcap file, read with the mcap library (handles ros2msg and ros2idl schemas).

    Files without a summary/index (an interrupted ``ros2 bag record``) are read linearly;
    a truncated tail is tolerated (``truncated`` becomes True, reading stops there).
    """

    storage = "mcap"

    def __init__(self, path: Path):
        from mcap.reader import make_reader

        self.path = path
        self.truncated = False
        #: what could not be read: dicts with file, reason, byte offset, bytes_unread
        self.damage: list[dict] = []
        try:
            self._fh = _CappedFile(path)
            magic = self._fh.read(8)
            if magic != MCAP_MAGIC:
                raise BagFormatError(f"{path}: not an MCAP file (bad magic {magic!r})")
            self._fh.seek(0)
            self._reader = make_reader(self._fh)
            try:
                summary = self._reader.get_summary()
            except Exception:
                summary = None  # footer/summary missing or damaged: read linearly
        except BagError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise BagFormatError(f"{path}: corrupt or truncated MCAP file ({type(exc).__name__}: "
                                 f"{exc})") from exc
        self.conns: list[_Conn] = []
        counts: dict[int, int] = {}
        self.start = self.end = None
        # Without chunk indexes the mcap library reads linearly and, asked for log-time
        # order, sorts the whole file in memory: scan once (streaming) for counts, times and
        # whether the file is already in log-time order (recorders write it so).
        self._linear = summary is None or not summary.chunk_indexes
        self._ordered = True
        self._n_readable: int | None = None
        if self._linear or summary.statistics is None:
            channels, schemas = {}, {}
            prev = None
            n = 0
            for schema, channel, message in self._scan():
                n += 1
                channels[channel.id] = channel
                if schema is not None:
                    schemas[schema.id] = schema
                counts[channel.id] = counts.get(channel.id, 0) + 1
                t = message.log_time
                if prev is not None and t < prev:
                    self._ordered = False
                prev = t
                self.start = t if self.start is None else min(self.start, t)
                self.end = t if self.end is None else max(self.end, t)
            if self.truncated:
                self._n_readable = n
            if summary is not None:
                channels.update(summary.channels)
                schemas.update(summary.schemas)
                if summary.statistics is not None and not self.truncated:
                    counts = dict(summary.statistics.channel_message_counts) or counts
        else:
            channels, schemas = summary.channels, summary.schemas
            counts = dict(summary.statistics.channel_message_counts)
            if summary.statistics.message_count:
                self.start = summary.statistics.message_start_time
                self.end = summary.statistics.message_end_time
        for cid, ch in sorted(channels.items()):
            schema = schemas.get(ch.schema_id)
            msgtype = schema.name if schema is not None else ""
            try:
                msgtype = normalize_msgtype(msgtype)
            except TypeRegistrationError:
                pass
            self.conns.append(
                _Conn(
                    topic=ch.topic,
                    msgtype=msgtype,
                    count=int(counts.get(cid, 0)),
                    qos=_parse_qos_text(ch.metadata.get("offered_qos_profiles", "")),
                    msgdef=schema.data.decode("utf-8", "replace") if schema is not None else "",
                    msgdef_fmt=schema.encoding if schema is not None else "",
                    handle=ch,
                )
            )

    def _linear_iter(self, topics=None, start=None, stop=None, fh=None):
        from mcap.reader import NonSeekingReader

        fh = fh if fh is not None else self._fh
        fh.seek(0)
        return NonSeekingReader(fh).iter_messages(
            topics=topics, log_time_order=False, starting_at=start, ending_before=stop
        )

    def _scan(self):
        """Every readable message, linearly; a damaged tail sets ``truncated``."""
        it = self._linear_iter()
        n = 0
        good_pos = 0
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as exc:
                if n == 0:  # nothing readable at all: not just a cut-off tail
                    self.close()
                    raise BagFormatError(
                        f"{self.path}: corrupt or truncated MCAP file ({type(exc).__name__}: "
                        f"{exc})"
                    ) from exc
                self.truncated = True
                size = self.path.stat().st_size
                self.damage.append({
                    "file": str(self.path),
                    "reason": f"damaged or cut-off MCAP tail ({type(exc).__name__}: {exc})",
                    "offset": int(good_pos),
                    "bytes_unread": int(max(0, size - good_pos)),
                    "messages_read": n,
                })
                return
            n += 1
            good_pos = self._fh.tell()
            yield item

    def messages(
        self, conns: Sequence[_Conn], start, stop, skip: bool = False
    ) -> Iterator[tuple[_Conn, int, bytes]]:
        by_id = {c.handle.id: c for c in conns}
        topics = sorted({c.topic for c in conns})
        if self._linear and not self._ordered:
            raise BagFormatError(
                f"{self.path}: MCAP file has no index and its messages are not in log-time order; "
                "re-index it (ros2 bag reindex / mcap recover) first"
            )
        # each stream gets its own file handle, so several may be consumed interleaved
        from mcap.reader import make_reader

        fh = _CappedFile(self.path)
        if self._linear:
            it = self._linear_iter(topics, start, stop, fh=fh)
        else:
            it = make_reader(fh).iter_messages(
                topics=topics, starting_at=start, ending_before=stop, log_time_order=True
            )
        n = 0
        try:
            for _schema, channel, message in it:
                n += 1
                conn = by_id.get(channel.id)
                if conn is None:
                    continue
                if channel.message_encoding not in ("cdr", ""):
                    raise BagFormatError(
                        f"{self.path}: topic {channel.topic} uses message encoding "
                        f"{channel.message_encoding!r}; only 'cdr' is supported"
                    )
                yield conn, message.log_time, message.data
        except BagError:
            raise
        except Exception as exc:
            if self.truncated:
                return  # the damaged tail found when opening
            reason = f"corrupt MCAP data ({type(exc).__name__}: {exc})"
            if not skip:
                raise BagFormatError(f"{self.path}: {reason}") from exc
            self.damage.append(_stop_record(self.path, reason, n))
        finally:
            fh.close()

    def close(self):
        fh = getattr(self, "_fh", None)
        if fh is not None:
            fh.close()
            self._fh = None


class _RosbagsSource:
    """A bag read through one of rosbags' readers (``_open_reader``); subclasses list the
    connections and name the format in messages (``kind``)."""

    storage = ""
    kind = ""  # "rosbag2", "ROS 1 bag": named in the errors

    def __init__(self, path: Path):
        self.path = path
        self.damage: list[dict] = []
        try:
            self._reader = self._open_reader(path)
            self._reader.open()
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise BagFormatError(
                f"{path}: cannot open {self.kind} ({type(exc).__name__}: {exc})") from exc
        r = self._reader
        self.start = r.start_time if r.message_count else None
        self.end = (r.end_time - 1) if r.message_count else None
        self.conns = [self._conn(c) for c in r.connections]

    def _open_reader(self, path: Path):
        raise NotImplementedError

    def _conn(self, c) -> _Conn:
        return _Conn(
            topic=c.topic,
            msgtype=normalize_msgtype(c.msgtype),
            count=int(c.msgcount),
            qos=self._qos(c),
            msgdef=c.msgdef.data or "",
            msgdef_fmt=self._msgdef_fmt(c),
            handle=c,
        )

    def _qos(self, c) -> list[dict]:
        return []

    def _msgdef_fmt(self, c) -> str:
        raise NotImplementedError

    def messages(self, conns, start, stop, skip: bool = False):
        by_id = {c.handle.id: c for c in conns}
        n = 0
        try:
            for conn, t, data in self._reader.messages(connections=[c.handle for c in conns],
                                                       start=start, stop=stop):
                n += 1
                yield by_id[conn.id], t, data
        except BagError:
            raise
        except Exception as exc:
            reason = f"corrupt {self.kind} data ({type(exc).__name__}: {exc})"
            if not skip:
                raise BagFormatError(f"{self.path}: {reason}") from exc
            self.damage.append(_stop_record(self.path, reason, n))

    def close(self):
        r = getattr(self, "_reader", None)
        if r is not None and getattr(r, "is_open", True):
            try:
                r.close()
            except Exception:
                pass
            self._reader = None


class _Rosbag2Source(_RosbagsSource):
    """A sqlite3 rosbag2 (directory or .db3) read through rosbags."""

    storage = "sqlite3"
    kind = "rosbag2"

    def _open_reader(self, path: Path):
        from rosbags.rosbag2 import Reader

        return Reader(path)

    def _qos(self, c) -> list[dict]:
        return [_qos_from_rosbags(q) for q in getattr(c.ext, "offered_qos_profiles", [])]

    def _msgdef_fmt(self, c) -> str:
        return {"MSG": "ros2msg", "IDL": "ros2idl"}.get(c.msgdef.format.name, "")


class _Ros1Source(_RosbagsSource):
    """A ROS 1 .bag read through rosbags (raw data are ROS 1 serialised)."""

    storage = "rosbag1"
    kind = "ROS 1 bag"

    def _open_reader(self, path: Path):
        from rosbags.rosbag1 import Reader

        return Reader(path)

    def _msgdef_fmt(self, c) -> str:
        return "ros1msg"


def _stop_record(path: Path, reason: str, n: int) -> dict:
    """A :attr:`BagReader.damage` entry for corrupt data that ended a stream."""
    return {"file": str(path), "reason": reason + "; reading stopped there", "offset": None,
            "bytes_unread": None, "messages_read": n}


def _sniff(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise BagFormatError(f"{path}: cannot read ({exc.strerror})") from exc
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "sqlite3"
    if head.startswith(ROS1_MAGIC[:13]):
        return "rosbag1"
    if not head:
        raise BagFormatError(f"{path}: file is empty")
    raise BagFormatError(f"{path}: not a bag (unknown file signature {head[:8]!r}; expected MCAP, "
                         "sqlite3 or ROS 1)")


def _open_file(path: Path):
    kind = _sniff(path)
    if kind == "mcap":
        return _McapSource(path)
    if kind == "sqlite3":
        if path.suffix != ".db3":  # rosbags dispatches on the suffix
            raise BagFormatError(f"{path}: sqlite3 bag files must end in .db3")
        return _Rosbag2Source(path)
    return _Ros1Source(path)


def _meta_list(info: dict, key: str, meta_path: Path) -> list:
    """``info[key]`` of a rosbag2 metadata mapping as a list (missing/empty: ``[]``).

    Raises:
        BagFormatError: the key holds something other than a list, naming file and key.
    """
    value = info.get(key)
    if value is None or value == "":
        return []
    if not isinstance(value, list):
        raise BagFormatError(
            f"{meta_path}: invalid rosbag2 metadata: {key} must be a list, "
            f"got {type(value).__name__}"
        )
    return value


def _expected_counts(info: dict) -> dict[str, int]:
    """Message counts per topic that ``metadata.yaml`` claims (entries it cannot read: none)."""
    out: dict[str, int] = {}
    for t in info.get("topics_with_message_count") or []:
        try:
            out[str(t["topic_metadata"]["name"])] = int(t["message_count"])
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _open_dir(path: Path) -> tuple[list, dict, dict]:
    """Storage sources of a rosbag2 directory, the metadata topics' QoS and message counts."""
    meta_path = path / "metadata.yaml"
    info: dict = {}
    if meta_path.exists():
        try:
            meta = yaml.safe_load(meta_path.read_text())
            info = meta["rosbag2_bagfile_information"]
            if not isinstance(info, dict):
                raise TypeError("rosbag2_bagfile_information is not a mapping")
        except Exception as exc:
            raise BagFormatError(f"{meta_path}: invalid rosbag2 metadata ({type(exc).__name__}: "
                                 f"{exc})") from exc
    storage_id = str(info.get("storage_identifier") or "")
    compression = str(info.get("compression_mode") or "").lower()
    meta_qos = {}
    for t in _meta_list(info, "topics_with_message_count", meta_path):
        try:
            md = t["topic_metadata"]
            meta_qos[md["name"]] = _parse_qos_text(md.get("offered_qos_profiles", ""))
        except (KeyError, TypeError):
            continue
    if info and storage_id == "sqlite3" or (info and compression not in ("", "none")):
        return [_Rosbag2Source(path)], meta_qos, _expected_counts(info)
    # mcap, empty or unknown storage identifier, or no metadata.yaml: open the files themselves
    files: list[Path] = []
    for rel in _meta_list(info, "relative_file_paths", meta_path):
        p = path / Path(str(rel)).name
        if p.exists():
            files.append(p)
        else:
            raise BagFormatError(f"{path}: storage file {p.name} listed in metadata.yaml is "
                                 "missing")
    if not files:
        files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())
    if not files:
        if info:
            raise BagFormatError(f"{path}: metadata.yaml lists no storage files and none (*.mcap, "
                                 "*.db3) were found")
        raise BagFormatError(f"{path}: not a rosbag2 directory (no metadata.yaml, no *.mcap or "
                             "*.db3 files)")
    sources = []
    try:
        for f in files:
            sources.append(_open_file(f))
    except BaseException:
        for s in sources:
            s.close()
        raise
    return sources, meta_qos, _expected_counts(info)


class BagReader:
    """A bag opened for streaming. Use :func:`open_bag`; a context manager.

    Attributes: ``path``, ``storage`` ("mcap"|"sqlite3"|"rosbag1"), ``topics``
    (list of :class:`TopicInfo`), ``start_ns``/``end_ns`` (first/last log time, 0 when empty),
    ``duration_ns`` (end - start), ``message_count``, ``typestore``.
    """

    def __init__(self, path: str | os.PathLike):
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"bag not found: {path}")
        if path.name == "metadata.yaml" and path.is_file():
            path = path.parent  # the bag directory was meant
        self.path = path
        meta_qos: dict = {}
        #: message counts by topic as metadata.yaml claims them (empty without one)
        self.expected_counts: dict[str, int] = {}
        #: messages skipped by ``messages(on_error="skip")``, by topic, and the first reason each
        self.skipped: dict[str, int] = {}
        self.skip_reasons: dict[str, str] = {}
        if path.is_dir():
            self._sources, meta_qos, self.expected_counts = _open_dir(path)
        else:
            self._sources = [_open_file(path)]
        self.storage = self._sources[0].storage
        #: True when a storage file had a damaged tail
        #: (interrupted recording); what precedes it is read
        self.truncated = any(getattr(src, "truncated", False) for src in self._sources)
        self.is_ros1 = self.storage == "rosbag1"
        self.typestore: Typestore = get_typestore(ros1=self.is_ros1)
        self._type_ok: dict[str, bool] = {}
        # merge connections of all files by (topic, msgtype)
        topics: dict[tuple[str, str], list] = {}
        order: list[tuple[str, str]] = []
        for src in self._sources:
            for c in src.conns:
                key = (c.topic, c.msgtype)
                if key not in topics:
                    topics[key] = [0, c.qos or meta_qos.get(c.topic, []), c]
                    order.append(key)
                topics[key][0] += c.count
        self._defs = {}
        for key in order:
            c = topics[key][2]
            if c.msgdef and key[1] not in self._defs:
                self._defs[key[1]] = (c.msgdef, c.msgdef_fmt)
        self.topics: list[TopicInfo] = [
            TopicInfo(name=k[0], msgtype=k[1], count=topics[k][0], qos_profiles=topics[k][1])
            for k in order
        ]
        starts = [s.start for s in self._sources if s.start is not None]
        ends = [s.end for s in self._sources if s.end is not None]
        self.start_ns: int = int(min(starts)) if starts else 0
        self.end_ns: int = int(max(ends)) if ends else 0
        self.duration_ns: int = self.end_ns - self.start_ns
        self.message_count: int = sum(t.count for t in self.topics)

    # -- context manager
    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for s in self._sources:
            s.close()

    # -- topics
    def topic(self, name: str) -> TopicInfo:
        """The :class:`TopicInfo` of ``name``; :class:`UnknownTopicError`
        listing the topics otherwise."""
        for t in self.topics:
            if t.name == name:
                return t
        raise UnknownTopicError(
            f"{self.path}: no topic {name!r}; topics are: {self._topic_list()}")

    def _topic_list(self) -> str:
        return ", ".join(f"{t.name} [{t.msgtype}]" for t in self.topics) or "(none)"

    @property
    def event_topics(self) -> list[TopicInfo]:
        return [t for t in self.topics if t.is_event_topic]

    # -- types
    def ensure_type(self, msgtype: str) -> None:
        """Make ``msgtype`` deserialisable (bag definition or
        typestore); :class:`UnknownTypeError` otherwise."""
        ok = self._type_ok.get(msgtype)
        if ok is None:
            ok = msgtype in self.typestore.fielddefs
            if not ok and msgtype in self._defs:
                text, fmt = self._defs[msgtype]
                try:
                    ok = register_definition(self.typestore, msgtype, text, fmt)
                except TypeRegistrationError as exc:
                    raise UnknownTypeError(f"{self.path}: {exc}") from exc
            if not ok and not self.is_ros1:  # old bags without definitions: try a ROS install
                try:
                    ok = register_from_ament(self.typestore, msgtype)
                except TypeRegistrationError:
                    ok = False
            self._type_ok[msgtype] = ok
        if not ok:
            raise UnknownTypeError(
                f"{self.path}: message type {msgtype!r} is not stored in the bag, not known to "
                "the typestore and not in the ament index; read it with raw_messages() or "
                "register it with teto_ros.io.typestore.register_definition"
            )

    def deserialize(self, data: bytes | memoryview, msgtype: str):
        """Deserialise one raw message of this bag (CDR; ROS 1 serialisation for ROS 1 bags)."""
        self.ensure_type(msgtype)
        try:
            if self.is_ros1:
                return self.typestore.deserialize_ros1(data, msgtype)
            return self.typestore.deserialize_cdr(data, msgtype)
        except Exception as exc:
            raise BagFormatError(
                f"{self.path}: cannot deserialise a {msgtype} message ({type(exc).__name__}: "
                f"{exc})"
            ) from exc

    # -- damage
    @property
    def damage(self) -> list[dict]:
        """What the storage files could not give: one dict per damaged file or stop.

        Keys: ``file``, ``reason``, ``offset`` (byte where reading stopped, or None),
        ``bytes_unread`` (or None) and ``messages_read`` (messages before the damage).
        """
        return [d for src in self._sources for d in src.damage]

    def read_report(self, read_counts: dict[str, int] | None = None) -> dict[str, Any]:
        """What a pass over the bag could not read, for commands to print and put in JSON.

        Args:
            read_counts: messages read per topic by the caller (compared with the counts that
                ``metadata.yaml`` claims, where it has them).

        Returns:
            ``{"complete", "truncated", "damage", "skipped_messages", "skip_reasons",
            "missing_messages"}``; ``complete`` is False when anything was cut off, skipped
            or missing.
        """
        missing: dict[str, int] = {}
        if read_counts is not None:
            for topic, n in read_counts.items():
                exp = self.expected_counts.get(topic)
                if exp is not None and exp > n + self.skipped.get(topic, 0):
                    missing[topic] = exp - n - self.skipped.get(topic, 0)
        damage = self.damage
        skipped = {k: v for k, v in self.skipped.items() if v}
        return {
            "complete": not (self.truncated or damage or skipped or missing),
            "truncated": bool(self.truncated),
            "damage": damage,
            "skipped_messages": skipped,
            "skip_reasons": dict(self.skip_reasons),
            "missing_messages": missing,
        }

    # -- streaming
    def _iter(self, topics, start_ns, stop_ns, skip=False) -> Iterator[tuple[_Conn, int, bytes]]:
        if isinstance(topics, str):
            topics = [topics]
        if topics is not None:
            wanted = set(topics)
            known = {t.name for t in self.topics}
            missing = sorted(wanted - known)
            if missing:
                raise UnknownTopicError(
                    f"{self.path}: no topic(s) {', '.join(map(repr, missing))}; topics are: "
                    f"{self._topic_list()}"
                )
        streams = []
        for src in self._sources:
            conns = [c for c in src.conns if topics is None or c.topic in wanted]
            if conns:
                streams.append(src.messages(conns, start_ns, stop_ns, skip=skip))
        if len(streams) == 1:
            return streams[0]
        return heapq.merge(*streams, key=lambda item: item[1])

    def messages(
        self,
        topics: Iterable[str] | str | None = None,
        start_ns: int | None = None,
        stop_ns: int | None = None,
        on_error: str = "raise",
    ) -> Iterator[tuple[str, str, int, Any]]:
        """Stream ``(topic, msgtype, t_log_ns, msg)`` in log-time order.

        Only messages with ``start_ns`` <= t < ``stop_ns`` come. ``on_error="skip"``: a message
        that does not deserialise is skipped and counted in ``skipped`` (by topic, first reason in
        ``skip_reasons``), and corrupt storage data ends the stream quietly,
        recorded in :attr:`damage`; "raise" (default) raises
        :class:`BagFormatError` for both.
        """
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        skip = on_error == "skip"
        it = self._iter(topics, start_ns, stop_ns, skip=skip)
        for conn, t, data in it:
            if not skip:
                yield conn.topic, conn.msgtype, t, self.deserialize(data, conn.msgtype)
                continue
            try:
                msg = self.deserialize(data, conn.msgtype)
            except UnknownTypeError:
                raise
            except BagFormatError as exc:
                self.skipped[conn.topic] = self.skipped.get(conn.topic, 0) + 1
                self.skip_reasons.setdefault(conn.topic, f"{exc} (log time {t} ns)")
                continue
            yield conn.topic, conn.msgtype, t, msg

    def raw_messages(
        self,
        topics: Iterable[str] | str | None = None,
        start_ns: int | None = None,
        stop_ns: int | None = None,
        cdr: bool = False,
    ) -> Iterator[tuple[str, str, int, bytes]]:
        """Like :meth:`messages` but yields the serialised bytes as stored: CDR for rosbag2,
        ROS 1 serialisation for ROS 1 bags (both accepted by :meth:`deserialize`).

        ``cdr=True`` converts ROS 1 data to CDR (ROS 2 layout, header ``seq`` dropped), ready to
        publish with rclpy (for rosbag2 it changes nothing). ``reader.typestore.ros1_to_cdr`` does
        the same conversion per message.
        """
        convert = cdr and self.is_ros1
        for conn, t, data in self._iter(topics, start_ns, stop_ns):
            if convert:
                self.ensure_type(conn.msgtype)
                try:
                    data = self.typestore.ros1_to_cdr(data, conn.msgtype)
                except Exception as exc:
                    raise BagFormatError(
                        f"{self.path}: cannot convert a {conn.msgtype} message on {conn.topic} to "
                        f"CDR ({type(exc).__name__}: {exc})"
                    ) from exc
            yield conn.topic, conn.msgtype, t, data


def open_bag(path: str | os.PathLike) -> BagReader:
    """Open a rosbag2 directory, a .db3, a .mcap or a ROS 1 .bag for reading.

    Raises FileNotFoundError for a missing path and :class:`BagFormatError` (a
    ``ValueError``) for anything that is not a readable bag.
    """
    return BagReader(path)


# --------------------------------------------------------------------------- writing


class BagWriter:
    """Write a rosbag2 (``storage="mcap"`` default, or ``"sqlite3"``) or ROS 1 (``"rosbag1"``) bag.

    ::

        with BagWriter("out_bag") as w:
            w.add_topic("/event_camera/events", "event_camera_msgs/msg/EventPacket", qos="sensor")
            w.write("/event_camera/events", t_ns, msg)

    ``msg`` is a rosbags dataclass (see :mod:`teto_ros.io.msgs`) or already serialised CDR
    bytes. The bag appears at ``path`` only when the writer closes without error; it is
    written into ``<path>.tmp-XXXX`` beside it meanwhile and removed on error. A rosbag2
    bag is a directory ``path/`` holding ``metadata.yaml`` and ``<name>_0.mcap|db3``; a ROS 1
    bag is the single file ``path`` (give it the ``.bag`` suffix). ``compression="zstd"``
    compresses MCAP chunks (read by ros2 bag, rosbags and the mcap library alike).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        storage: str = "mcap",
        typestore: Typestore | None = None,
        overwrite: bool = False,
        compression: str | None = None,
    ):
        self.path = Path(path)
        if storage not in ("mcap", "sqlite3", "rosbag1"):
            raise BagWriteError(f"unknown storage {storage!r}; expected 'mcap', 'sqlite3' or "
                                "'rosbag1'")
        if compression not in (None, "", "none", "zstd"):
            raise BagWriteError(f"unknown compression {compression!r}; expected None or 'zstd'")
        compression = None if compression in (None, "", "none") else compression
        if compression and storage != "mcap":
            raise BagWriteError(f"compression={compression!r} is only supported for "
                                "storage='mcap' (chunk compression)")
        self.compression = compression
        self.storage = storage
        if self.path.exists() and not overwrite:
            raise BagWriteError(f"{self.path} exists already (pass overwrite=True to replace it)")
        if not self.path.parent.is_dir():
            raise BagWriteError(f"{self.path}: parent directory {self.path.parent} does not exist")
        self.overwrite = overwrite
        self.typestore = (typestore if typestore is not None
                          else get_typestore(ros1=storage == "rosbag1"))
        self._tmp = make_temp_dir(self.path)  # stale temporaries of killed writers go first
        self._conns: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._counts: dict[str, int] = {}
        self._closed = False
        try:
            if storage == "rosbag1":
                from rosbags.rosbag1 import Writer as Ros1Writer

                self._inner = self._tmp / self.path.name
                self._writer = Ros1Writer(self._inner)
            else:
                from rosbags.rosbag2 import StoragePlugin, Writer

                self._stem_dir = self._tmp / f"{self.path.name}_0"
                plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
                self._writer = Writer(self._stem_dir, version=8, storage_plugin=plugin)
                if compression == "zstd":
                    # zstd-compressed MCAP chunks, as ros2 bag's zstd presets
                    from rosbags.rosbag2 import CompressionFormat, CompressionMode

                    self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
        except BaseException:
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise

    # -- topics
    def add_topic(
        self,
        name: str,
        msgtype: str,
        qos: str | dict | Sequence[dict] | None = "sensor",
        msgdef: str | None = None,
    ) -> None:
        """Declare a topic. ``qos``: "sensor" (BEST_EFFORT, KEEP_LAST(1000), VOLATILE), "reliable",
        "static", a dict of QoS fields, or a list of such dicts. ``msgdef``: a .msg definition for
        a type the typestore does not know (otherwise it is looked up in the ament index)."""
        self._check_open()
        if not isinstance(name, str) or not name.startswith("/"):
            raise BagWriteError(f"topic name {name!r} must be an absolute name starting with '/'")
        if name in self._conns:
            raise BagWriteError(f"topic {name} was added already")
        msgtype = normalize_msgtype(msgtype)
        if msgtype not in self.typestore.fielddefs and msgdef is None:
            try:  # on a ROS install: the package's own .msg files
                register_from_ament(self.typestore, msgtype)
            except TypeRegistrationError as exc:
                raise BagWriteError(f"topic {name}: {exc}") from exc
        if msgtype not in self.typestore.fielddefs:
            if msgdef is None:
                raise BagWriteError(
                    f"unknown message type {msgtype!r} for topic {name}: not in the typestore nor "
                    "in the ament index (AMENT_PREFIX_PATH); pass msgdef= to define it"
                )
            register_definition(self.typestore, msgtype, msgdef,
                                "ros1msg" if self.storage == "rosbag1" else "ros2msg")
        if self.storage == "rosbag1":
            latching = 1 if qos == "static" else None
            conn = self._writer.add_connection(name, msgtype, typestore=self.typestore,
                                               latching=latching)
        else:
            if isinstance(qos, (list, tuple)):
                profiles = [qos_profile(q) for q in qos]
            else:
                profiles = [qos_profile(qos)]
            conn = self._writer.add_connection(
                name, msgtype, typestore=self.typestore,
                offered_qos_profiles=[_qos_to_rosbags(p) for p in profiles]
            )
        self._conns[name] = conn
        self._types[name] = msgtype
        self._counts[name] = 0

    # -- messages
    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """Write one message (dataclass or CDR bytes) with
        log time ``t_ns`` (int ns since epoch)."""
        self._check_open()
        conn = self._conns.get(topic)
        if conn is None:
            raise BagWriteError(f"topic {topic!r} was not added (known: {sorted(self._conns)})")
        if (isinstance(t_ns, bool) or not isinstance(t_ns, (int,))
            and not hasattr(t_ns, "__index__")):
            raise BagWriteError(f"{topic}: log time must be an integer (ns), got "
                                f"{type(t_ns).__name__}")
        t_ns = int(t_ns)
        if t_ns < 0 or t_ns >= 2**63:
            raise BagWriteError(f"{topic}: log time {t_ns} ns is out of range")
        msgtype = self._types[topic]
        try:
            if isinstance(msg, (bytes, bytearray, memoryview)):
                data = bytes(msg)
                if self.storage == "rosbag1":
                    data = self.typestore.cdr_to_ros1(data, msgtype)
            elif self.storage == "rosbag1":
                data = self.typestore.serialize_ros1(msg, msgtype)
            else:
                data = self.typestore.serialize_cdr(msg, msgtype)
        except Exception as exc:
            raise BagWriteError(
                f"{topic}: cannot serialise a {type(msg).__name__} as {msgtype} "
                f"({type(exc).__name__}: {exc})"
            ) from exc
        self._writer.write(conn, t_ns, data)
        self._counts[topic] += 1

    @property
    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    # -- closing
    def _check_open(self):
        if self._closed:
            raise BagWriteError(f"{self.path}: writer is closed")

    def close(self, before_publish: Callable[[Path], Any] | None = None) -> Path:
        """Finish the bag and move it to ``path`` (atomic rename).

        Args:
            before_publish: called with the finished bag (its directory, or the ROS 1 file)
                while it is still a temporary: files added to the directory then appear
                with the bag, at once (an error there discards the bag).

        Returns:
            ``path``.
        """
        if self._closed:
            return self.path
        try:
            self._writer.close()
            self._closed = True
            if self.storage == "rosbag1":
                produced = self._inner
            else:
                # rosbags names the storage file after its directory, so the temp dir is
                # called <name>_0 and the file <name>_0.<ext>, as ros2 bag record names it.
                produced = self._stem_dir
            if before_publish is not None:
                before_publish(produced)
            trash = None
            if self.path.exists():
                trash = self._tmp / ".old"
                os.replace(self.path, trash)
            os.replace(produced, self.path)
        except BaseException:
            self._closed = True
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise
        shutil.rmtree(self._tmp, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Discard everything written so far (nothing appears at ``path``)."""
        if not self._closed:
            self._closed = True
            try:
                self._writer.abort() if hasattr(self._writer, "abort") else None
            except Exception:
                pass
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    def __del__(self):  # a writer dropped without close() leaves nothing behind
        try:
            if not self._closed:
                import warnings

                warnings.warn(
                    f"BagWriter({self.path}) was never closed: the bag is discarded",
                    ResourceWarning, stacklevel=2
                )
                self.abort()
        except Exception:
            pass


def pick_event_topic(reader: BagReader, topic: str | None = None) -> TopicInfo:
    """The event topic to read (``teto events``, ``teto
    track``): the one asked for, else the only one.

    Args:
        reader: an open bag.
        topic: the topic name; None or "" = the bag's only event topic.

    Returns:
        The topic's :class:`TopicInfo`.

    Raises:
        UnknownTopicError: ``topic`` is missing or carries no events, or there is no event topic,
            or several without ``topic``.
    """
    if topic:
        info = reader.topic(topic)
        if not info.is_event_topic:
            raise UnknownTopicError(
                f"{reader.path}: topic {topic} has type {info.msgtype}, not an event message type"
            )
        return info
    evs = reader.event_topics
    if not evs:
        listed = ", ".join(f"{t.name} [{t.msgtype}]" for t in reader.topics) or "none"
        raise UnknownTopicError(f"{reader.path}: no event topic in the bag; topics are: {listed}")
    if len(evs) > 1:
        names = ", ".join(f"{t.name} [{t.msgtype}]" for t in evs)
        raise UnknownTopicError(f"{reader.path}: several event topics ({names}); choose one with "
                                "--topic")
    return evs[0]
