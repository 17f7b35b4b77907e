"""Message type registration for reading and writing bags without a ROS install.

rosbags ships the standard ROS 2 / ROS 1 message types but none of the event-camera
ones. They are registered here from their field lists (see
``shared/docs/event_formats.md``):

- ``event_camera_msgs/msg/EventPacket`` (the ROS 2 standard) and the same fields under
  the older name ``event_array_msgs/msg/EventArray``;
- the legacy per-event arrays ``dvs_msgs/msg/Event``+``EventArray`` and
  ``prophesee_event_msgs/msg/Event``+``EventArray`` (ROS 2 flavour with
  ``builtin_interfaces/Time ts``, ROS 1 flavour with ``time ts`` and a ROS 1 Header).

ROS 1 spellings without ``/msg/`` (``dvs_msgs/EventArray``) are accepted everywhere a
type name is taken (:func:`normalize_msgtype`).

:func:`get_typestore` returns a *fresh* store each call so that a bag may register the
definitions it carries without touching anybody else's store; :func:`default_typestore`
is a shared, read-only-by-convention instance for serialising/deserialising known types.
"""

from __future__ import annotations

import functools

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg
from rosbags.typesys import get_typestore as _rosbags_typestore
from rosbags.typesys.store import Typestore

__all__ = [
    "EVENT_PACKET_TYPES",
    "LEGACY_EVENT_ARRAY_TYPES",
    "EVENT_MSGTYPES",
    "TypeRegistrationError",
    "get_typestore",
    "default_typestore",
    "normalize_msgtype",
    "is_event_msgtype",
    "register_definition",
    "register_from_ament",
    "find_ament_msg_file",
    "Typestore",
    "Ros1Typestore",
]

#: Base rosbags stores (ROS 2 Jazzy definitions of the standard types; ROS 1 Noetic).
ROS2_BASE = Stores.ROS2_JAZZY
ROS1_BASE = Stores.ROS1_NOETIC

EVENT_PACKET_MSG = """\
std_msgs/Header header
uint32 height
uint32 width
uint64 seq
uint64 time_base
string encoding
bool is_bigendian
uint8[] events
"""

LEGACY_EVENT_MSG_ROS2 = """\
uint16 x
uint16 y
builtin_interfaces/Time ts
bool polarity
"""

LEGACY_EVENT_MSG_ROS1 = """\
uint16 x
uint16 y
time ts
bool polarity
"""

EVENT_PACKET_TYPES = frozenset({"event_camera_msgs/msg/EventPacket",
                                "event_array_msgs/msg/EventArray"})
LEGACY_EVENT_ARRAY_TYPES = frozenset({"dvs_msgs/msg/EventArray",
                                      "prophesee_event_msgs/msg/EventArray"})
EVENT_MSGTYPES = EVENT_PACKET_TYPES | LEGACY_EVENT_ARRAY_TYPES


class TypeRegistrationError(ValueError):
    """A message definition could not be parsed or conflicts with a known type."""


def normalize_msgtype(name: str) -> str:
    """``pkg/Type`` (ROS 1 spelling) -> ``pkg/msg/Type``; ``pkg/msg/Type`` unchanged."""
    if not isinstance(name, str) or not name or name.count("/") not in (1, 2):
        raise TypeRegistrationError(f"invalid message type name {name!r} (expected 'pkg/msg/Type' "
                                    "or 'pkg/Type')")
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def is_event_msgtype(name: str) -> bool:
    """True for any of the registered event message types (either spelling)."""
    try:
        return normalize_msgtype(name) in EVENT_MSGTYPES
    except TypeRegistrationError:
        return False


def _event_types(ros1: bool) -> dict:
    header = "std_msgs/Header header"
    legacy_event = LEGACY_EVENT_MSG_ROS1 if ros1 else LEGACY_EVENT_MSG_ROS2
    types: dict = {}
    for name in sorted(EVENT_PACKET_TYPES):
        types.update(get_types_from_msg(EVENT_PACKET_MSG, name))
    for pkg in ("dvs_msgs", "prophesee_event_msgs"):
        types.update(get_types_from_msg(legacy_event, f"{pkg}/msg/Event"))
        array = f"{header}\nuint32 height\nuint32 width\n{pkg}/Event[] events\n"
        types.update(get_types_from_msg(array, f"{pkg}/msg/EventArray"))
    return types


class Ros1Typestore(Typestore):
    """A ROS 1 (Noetic) store whose byte-level conversions work.

    rosbags converts ROS 1 <-> CDR with the *ROS 2* definitions (it drops/adds the ROS 1
    ``Header.seq`` itself); on a ROS 1 store those conversions misread the header. This
    store keeps a ROS 2 companion (``cdr_store``) for them, and registers new types into
    both, so ``store.ros1_to_cdr(raw, type)`` gives CDR that ROS 2 subscribers understand.
    """

    def __init__(self) -> None:
        import importlib

        super().__init__(importlib.import_module(f"rosbags.typesys.stores.{ROS1_BASE.value}"))
        self.cdr_store = _rosbags_typestore(ROS2_BASE)
        self.cdr_store.register(_event_types(False))

    def register(self, typs) -> None:
        super().register(typs)
        new = {k: v for k, v in typs.items() if k not in self.cdr_store.fielddefs}
        if new:
            self.cdr_store.register(new)

    def ros1_to_cdr(self, raw, typename: str):
        return self.cdr_store.ros1_to_cdr(raw, typename)

    def cdr_to_ros1(self, raw, typename: str):
        return self.cdr_store.cdr_to_ros1(raw, typename)


def get_typestore(ros1: bool = False) -> Typestore:
    """A new rosbags typestore with all standard types plus the event-camera types.

    ``ros1=True`` gives the ROS 1 (Noetic) flavour used for ROS 1 bags (a
    :class:`Ros1Typestore`: ``ros1_to_cdr``/``cdr_to_ros1`` convert correctly).
    """
    if ros1:
        store = Ros1Typestore()
    else:
        store = _rosbags_typestore(ROS2_BASE)
    store.register(_event_types(ros1))
    return store


@functools.lru_cache(maxsize=2)
def default_typestore(ros1: bool = False) -> Typestore:
    """A shared store (do not register into it; use :func:`get_typestore` for that)."""
    return get_typestore(ros1)


def register_definition(store: Typestore, msgtype: str, msgdef: str, fmt: str = "ros2msg") -> bool:
    """Register the types of one stored message definition into ``store``.

    ``fmt`` is ``"ros2msg"``/``"msg"``/``"ros1msg"`` (concatenated .msg text with
    ``MSG: pkg/Type`` separators) or ``"ros2idl"``/``"idl"``/``"omgidl"``. Types the store
    already knows are kept as they are (the store's definition wins). Returns True when
    ``msgtype`` is known afterwards. Raises :class:`TypeRegistrationError` when the text
    cannot be parsed.
    """
    msgtype = normalize_msgtype(msgtype)
    if not msgdef or not msgdef.strip():
        return msgtype in store.fielddefs
    fmt = (fmt or "").lower()
    try:
        if fmt in ("ros2idl", "idl", "omgidl") or msgdef.lstrip("=\n").startswith("IDL: "):
            types = {}
            for section in _idl_sections(msgdef):
                types.update(get_types_from_idl(section))
        else:
            types = get_types_from_msg(msgdef, msgtype)
    except Exception as exc:  # rosbags raises several parser error types
        raise TypeRegistrationError(f"cannot parse the {fmt or 'msg'} definition of {msgtype}: "
                                    f"{exc}") from exc
    new = {k: v for k, v in types.items() if k not in store.fielddefs}
    missing = sorted(set(_referenced(new)) - set(new) - set(store.fielddefs))
    if missing:
        raise TypeRegistrationError(
            f"the definition of {msgtype} refers to unknown type(s) {', '.join(missing)}"
        )
    if new:
        try:
            store.register(new)
        except Exception as exc:
            raise TypeRegistrationError(
                f"cannot register the definition of {msgtype}: {exc}") from exc
    return msgtype in store.fielddefs


def find_ament_msg_file(msgtype: str, prefixes: str | None = None):
    """``<prefix>/share/<pkg>/msg/<Type>.msg`` of ``msgtype``
    on AMENT_PREFIX_PATH (None if absent)."""
    import os
    from pathlib import Path

    pkg, kind, name = normalize_msgtype(msgtype).split("/")
    paths = prefixes if prefixes is not None else os.environ.get("AMENT_PREFIX_PATH", "")
    for prefix in [p for p in paths.split(os.pathsep) if p]:
        f = Path(prefix) / "share" / pkg / kind / f"{name}.msg"
        if f.is_file():
            return f
    return None


def register_from_ament(store: Typestore, msgtype: str, prefixes: str | None = None) -> bool:
    """Register ``msgtype`` (and the types it uses) from the .msg files of a ROS install.

    Looks in ``share/<pkg>/msg/`` under each prefix of ``AMENT_PREFIX_PATH`` (or ``prefixes``).
    Returns True when ``msgtype`` is known afterwards; False when a definition is missing.
    """
    msgtype = normalize_msgtype(msgtype)
    pending = [msgtype]
    collected: dict = {}
    while pending:
        name = pending.pop()
        if name in store.fielddefs or name in collected:
            continue
        f = find_ament_msg_file(name, prefixes)
        if f is None:
            return False
        try:
            types = get_types_from_msg(f.read_text(), name)
        except Exception as exc:
            raise TypeRegistrationError(f"cannot parse {f} ({exc})") from exc
        collected.update(types)
        pending.extend(r for r in _referenced(types) if r not in store.fielddefs
                       and r not in collected)
    if collected:
        store.register(collected)
    return msgtype in store.fielddefs


def _referenced(types: dict) -> list[str]:
    """Type names referenced by fields (directly or as array/sequence elements)."""
    out = []

    def walk(desc):
        kind, rest = desc
        name = getattr(kind, "name", str(kind))
        if name == "NAME":
            out.append(rest)
        elif name in ("ARRAY", "SEQUENCE"):
            walk(rest[0])

    for _consts, fields in types.values():
        for _fname, desc in fields:
            walk(desc)
    return out


def _idl_sections(text: str) -> list[str]:
    """rosbag2's ``ros2idl`` schema: IDL files joined by ``=====`` + ``IDL: pkg/msg/Type`` lines.

    Each file is parsed on its own; preprocessor lines (``#include``) are dropped, the
    included definitions being part of the same schema (or already in the store).
    """
    sections: list[list[str]] = [[]]
    for line in text.splitlines():
        if line and set(line) == {"="}:
            continue
        if line.startswith("IDL: "):
            sections.append([])
            continue
        if line.lstrip().startswith("#"):
            continue
        sections[-1].append(line)
    return ["\n".join(sec) + "\n" for sec in sections if any(x.strip() for x in sec)]
