"""Write a simulation as a rosbag2 bag (driver-like topics) plus its ground truth.

Topics:

- ``/event_camera/events``: ``event_camera_msgs/msg/EventPacket``, encoding ``evt3`` (one
  stateful encoder over the whole stream), one message per ``packet_ns`` of sensor time
  (empty intervals publish nothing), ``seq`` 0, 1, 2, ... without gaps, ``time_base`` 0,
  ``header.stamp`` = ``epoch_ns`` + sensor time of the packet's first event, QoS like the
  drivers (BEST_EFFORT, KEEP_LAST 1000, VOLATILE);
- ``/camera/image_raw``: ``sensor_msgs/msg/Image`` rgb8 at the frame times,
  ``header.stamp`` = ``epoch_ns`` + frame sensor time.

Log time of every message = its header stamp. The ground truth (scene + timing) goes to
``BAG/ground_truth.json``; it appears with the bag, at once (an interrupted or failed
write leaves neither).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from teto_ros.sim.groundtruth import GT_FILENAME

EVENT_TOPIC = "/event_camera/events"
IMAGE_TOPIC = "/camera/image_raw"
EVENT_MSGTYPE = "event_camera_msgs/msg/EventPacket"
IMAGE_MSGTYPE = "sensor_msgs/msg/Image"
DEFAULT_EPOCH_NS = 1_700_000_000 * 1_000_000_000
DRIVER_QOS = {"history": "keep_last", "depth": 1000, "reliability": "best_effort",
              "durability": "volatile"}


class _FallbackEvt3Encoder:
    """Minimal stateless-per-event evt3 writer (TIME_HIGH, TIME_LOW, ADDR_Y, ADDR_X per event),
    used only when teto_ros.events has no encoder. Valid evt3, just not compact."""

    def encode(self, events) -> bytes:
        ev = np.asarray(events)
        if ev.size == 0:
            return b""
        t_us = ev["t"].astype(np.int64) // 1000
        w = np.empty((ev.size, 4), np.uint16)
        w[:, 0] = (0x8 << 12) | ((t_us >> 12) & 0xFFF)
        w[:, 1] = (0x6 << 12) | (t_us & 0xFFF)
        w[:, 2] = (0x0 << 12) | (ev["y"].astype(np.uint16) & 0x7FF)
        w[:, 3] = ((0x2 << 12) | ((ev["polarity"].astype(np.uint16) & 1) << 11)
                   | (ev["x"].astype(np.uint16) & 0x7FF))
        return w.astype("<u2").tobytes()


def make_evt3_encoder():
    """The project's stateful evt3 encoder (teto_ros.events.codecs / .evt3), else a fallback."""
    try:
        from teto_ros.events.codecs import Evt3Encoder  # the contract's home

        return Evt3Encoder()
    except ImportError:
        pass
    try:
        from teto_ros.events.evt3 import Evt3Encoder

        return Evt3Encoder()
    except ImportError:
        return _FallbackEvt3Encoder()


def packet_bounds(t_ns: np.ndarray, t_start_ns: int, packet_ns: int) -> list[tuple[int, int]]:
    """(begin, end) index pairs of the non-empty ``packet_ns`` intervals of sorted times."""
    if t_ns.size == 0:
        return []
    b = (np.asarray(t_ns, np.int64) - int(t_start_ns)) // int(packet_ns)
    cuts = np.flatnonzero(np.diff(b)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [t_ns.size]])
    return list(zip(starts.tolist(), ends.tolist()))


def write_sim_bag(
    result,
    out,
    *,
    storage: str = "mcap",
    epoch_ns: int = DEFAULT_EPOCH_NS,
    packet_ns: int = 1_000_000,
    images: bool = True,
    overwrite: bool = False,
    progress: bool = False,
    frame_id: str = "camera",
    compress: bool = False,
) -> Path:
    """Write ``result`` (a :class:`~teto_ros.sim.esim.SimResult`) to the bag directory ``out``.

    Returns the bag path. Raises ``ValueError`` subclasses (from the bag writer) for a bad
    target, e.g. an existing ``out`` without ``overwrite``. ``compress`` (MCAP only): rewrite
    the file with zstd-compressed chunks (standard MCAP; ``ros2 bag`` and the project's reader
    read it; rosbag2's own ``compression_*`` fields stay empty).
    """
    from teto_ros.io.bags import BagWriter
    from teto_ros.io.msgs import event_packet, image

    if int(packet_ns) <= 0:
        raise ValueError(f"write_sim_bag: packet_ns must be > 0, got {packet_ns}")
    out = Path(out)
    gt = result.gt
    ev = result.events
    w, h = gt.width, gt.height
    bounds = packet_bounds(ev["t"], gt.t_start_ns, packet_ns)
    enc = make_evt3_encoder()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(bounds), unit="pkt", desc="write bag", leave=False)
    n_img = len(result.frame_times_ns) if images else 0
    fi = 0
    gt.extra.update(
        {
            "epoch_ns": int(epoch_ns),
            "event_topic": EVENT_TOPIC,
            "image_topic": IMAGE_TOPIC if n_img else None,
            "packet_ns": int(packet_ns),
            "n_events": int(ev.size),
            "n_packets": len(bounds),
            "ros_time": "header.stamp = epoch_ns + sensor time (ns)",
        }
    )

    def finish(bag_dir: Path) -> None:  # compressed and with its ground truth before it appears
        if compress and storage == "mcap":
            for f in sorted(bag_dir.glob("*.mcap")):
                recompress_mcap(f)
        gt.save(bag_dir / GT_FILENAME)

    bw = BagWriter(out, storage=storage, overwrite=overwrite)
    try:
        bw.add_topic(EVENT_TOPIC, EVENT_MSGTYPE, qos=DRIVER_QOS)
        if images and n_img:
            bw.add_topic(IMAGE_TOPIC, IMAGE_MSGTYPE, qos="reliable")

        def flush_images(upto_ns):
            nonlocal fi
            while fi < n_img and int(result.frame_times_ns[fi]) <= upto_ns:
                st = int(epoch_ns) + int(result.frame_times_ns[fi])
                bw.write(IMAGE_TOPIC, st, image(result.frames[fi], "rgb8", stamp_ns=st,
                                                frame_id=frame_id))
                fi += 1

        for seq, (a, b) in enumerate(bounds):
            t_first = int(ev["t"][a])
            flush_images(t_first)
            payload = enc.encode(ev[a:b])
            st = int(epoch_ns) + t_first
            msg = event_packet(payload, w, h, encoding="evt3", seq=seq, time_base=0, stamp_ns=st,
                               frame_id=frame_id)
            bw.write(EVENT_TOPIC, st, msg)
            if bar is not None:
                bar.update(1)
        flush_images(2**62)
    except BaseException:
        bw.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    bw.close(before_publish=finish)
    return out


def recompress_mcap(path) -> Path:
    """Rewrite an MCAP file in place (atomically) with zstd-compressed chunks, keeping the header,
    schemas, channels (with their QoS metadata), messages
    (times, sequence) and metadata records."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from teto_ros.io.atomic import atomic_file

    path = Path(path)
    with open(path, "rb") as fin, atomic_file(path) as fout:
        reader = make_reader(fin)
        header = reader.get_header()
        summary = reader.get_summary()
        writer = Writer(fout, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024)
        writer.start(profile=header.profile, library=header.library)
        schema_ids, channel_ids = {}, {}
        for sid, sc in sorted(summary.schemas.items()):
            schema_ids[sid] = writer.register_schema(sc.name, sc.encoding, sc.data)
        for cid, ch in sorted(summary.channels.items()):
            channel_ids[cid] = writer.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata)
            )
        for _schema, ch, msg in reader.iter_messages(log_time_order=False):
            writer.add_message(
                channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time, sequence=msg.sequence
            )
        for md in reader.iter_metadata():
            writer.add_metadata(md.name, dict(md.metadata))
        writer.finish()
    return path
