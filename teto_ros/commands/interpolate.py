"""``teto interpolate BAG --out OUT.mcap --factor K``: a bag's camera images at K times the rate.

Reads the bag's image topic (``sensor_msgs/msg/Image``: rgb8, bgr8 or mono8) and event topic
(found by type when the bag has one of each; ``--images-topic`` / ``--events-topic``
otherwise), and writes a rosbag2 MCAP bag with one topic, ``/interpolation_node/image``
(``sensor_msgs/msg/Image``, the input's encoding): in time order every input frame unchanged
at its own stamp and K - 1 new frames between each consecutive pair at
``t0 + i (t1 - t0) // K`` (the input images' clock). ``OUT.mcap`` gives one MCAP file, any
other name a rosbag2 directory. ``--video OUT.mp4`` writes the same frames as H.264 MP4 at
the new rate (``--side-by-side``: with the input beside them). The backend (default
``splat``: event flow, weight-free) is :mod:`teto_ros.vfi`; ``BAG`` may also be a dataset
sequence (:func:`teto_ros.datasets.open_source`).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from teto_ros.commands import partial
from teto_ros.commands.track import _OutputBag, bag_time_reached, interrupted_line
from teto_ros.io.atomic import abort_outputs, close_outputs
from teto_ros.vfi.base import VfiError

OUTPUT_TOPIC = "/interpolation_node/image"
IMAGE_TYPE = "sensor_msgs/msg/Image"
ENCODINGS = ("rgb8", "bgr8", "mono8")


def pick_topics(reader, images_topic: str | None, events_topic: str | None):
    """The image and event topics of a bag (by name, or by type when there is one of each).

    Args:
        reader: an open bag / dataset source.
        images_topic: the image topic's name, or None to find it by type.
        events_topic: the event topic's name, or None.

    Returns:
        ``(image TopicInfo, event TopicInfo)``.
    """
    listing = ", ".join(f"{t.name} [{t.msgtype}]" for t in reader.topics)
    if images_topic:
        img = reader.topic(images_topic)
        if img.msgtype != IMAGE_TYPE:
            raise VfiError(
                f"{reader.path}: topic {images_topic} has type {img.msgtype}, not {IMAGE_TYPE}"
            )
    else:
        imgs = [t for t in reader.topics if t.msgtype == IMAGE_TYPE]
        if not imgs:
            raise VfiError(
                f"{reader.path}: no image topic ({IMAGE_TYPE}) to interpolate; "
                f"topics are: {listing}"
            )
        if len(imgs) > 1:
            raise VfiError(
                f"{reader.path}: several image topics "
                f"({', '.join(t.name for t in imgs)}): choose with --images-topic"
            )
        img = imgs[0]
    if events_topic:
        ev = reader.topic(events_topic)
        if not ev.is_event_topic:
            raise VfiError(
                f"{reader.path}: topic {events_topic} has type {ev.msgtype}, "
                "not an event message type"
            )
    else:
        evs = reader.event_topics
        if not evs:
            raise VfiError(f"{reader.path}: no event topic; topics are: {listing}")
        if len(evs) > 1:
            raise VfiError(
                f"{reader.path}: several event topics "
                f"({', '.join(t.name for t in evs)}): choose with --events-topic"
            )
        ev = evs[0]
    if img.count < 2:
        raise VfiError(
            f"{reader.path}: {img.name} has {img.count} image(s): interpolation needs at least two"
        )
    return img, ev


class OutputBag(_OutputBag):
    """The output bag: one Image topic; a ``.mcap`` target becomes a single file (atomic).
    ``close`` / ``abort`` are ``teto track``'s.

    Args:
        out: ``NAME.mcap`` or a rosbag2 directory.
        topic: the image topic to write.
    """

    def __init__(self, out, topic: str = OUTPUT_TOPIC) -> None:  # noqa: D107
        from teto_ros.io.atomic import make_temp_dir
        from teto_ros.io.bags import BagWriter

        self.out = Path(out)
        if not self.out.parent.is_dir():
            raise FileNotFoundError(f"output directory {self.out.parent} does not exist")
        self.single = self.out.suffix == ".mcap"
        self._tmp = make_temp_dir(self.out) if self.single else None
        target = self._tmp / "bag" if self.single else self.out
        self.writer = BagWriter(target, storage="mcap", overwrite=not self.single)
        self.topic = topic
        self.topics = {}
        self.writer.add_topic(topic, IMAGE_TYPE, qos="reliable")
        self.count = 0

    def write_image(self, image, encoding: str, stamp_ns: int, frame_id: str) -> None:
        """Write one frame as ``sensor_msgs/Image`` stamped (and logged) at ``stamp_ns``."""
        from teto_ros.io.msgs import image as image_msg

        msg = image_msg(image, encoding, stamp_ns=int(stamp_ns), frame_id=frame_id,
                        store=self.writer.typestore)
        self.write(self.topic, int(stamp_ns), msg)
        self.count += 1


def run_interpolate(
    bag,
    out,
    factor: int,
    video=None,
    side_by_side: bool = False,
    backend: str = "splat",
    backend_options: dict | None = None,
    images_topic: str | None = None,
    events_topic: str | None = None,
    start_s: float | None = None,
    duration_s: float | None = None,
    progress: bool = True,
    on_frame=None,
    context_events: int = 20_000,
    stop: Any = None,
) -> dict[str, Any]:
    """Interpolate the images of ``bag`` and write ``out`` (and ``video``); returns a summary.

    Args:
        bag: input bag or dataset sequence.
        out: output bag (``.mcap`` file or rosbag2 directory); None: no bag.
        factor: K >= 1.
        video: optional .mp4 path (H.264).
        side_by_side: the video shows the input beside the output.
        backend: interpolation backend name.
        backend_options: its keyword options.
        images_topic: image topic (None: by type).
        events_topic: event topic (None: by type).
        start_s: skip the images stamped less than this many seconds after the first one.
        duration_s: use the images within this many seconds after the start.
        progress: show a progress bar on stderr.
        on_frame: optional ``callback(OutputFrame, encoding, frame_id)`` for every output
            frame in order (``interpolation_node`` publishes them).
        context_events: events awaited / kept beyond each interval's frames.
        stop: a :class:`teto_ros.cli.StopRequest`: once requested (SIGINT / SIGTERM) the
            run stops after the current message and writes the frames completed so far
            (the intervals already interpolated; no extrapolation past the last input
            frame); the summary's ``interrupted`` says so.

    Returns:
        The summary dictionary (counts, paths, timing, read report, ``interrupted``).
    """
    from teto_ros.contract.messages import image_to_array
    from teto_ros.datasets import open_source
    from teto_ros.events.codecs import StreamDecoder
    from teto_ros.vfi.base import make_interpolator
    from teto_ros.vfi.flow import default_window_events
    from teto_ros.vfi.pipeline import InterpolationPipeline
    from teto_ros.vfi.video import H264Writer, to_rgb

    if int(factor) < 1:
        raise VfiError(f"--factor must be >= 1, got {factor}")
    for name, v in (("--start", start_s), ("--duration", duration_s)):
        if v is not None and not v >= 0:
            raise VfiError(f"{name} must be >= 0 seconds, got {v}")
    wall0 = time.perf_counter()
    with open_source(bag) as reader:
        img_info, ev_info = pick_topics(reader, images_topic, events_topic)
        interp = make_interpolator(backend, **(backend_options or {}))
        decoder = StreamDecoder()
        pipe = InterpolationPipeline(interp, factor, to_sensor=decoder.timesync.to_sensor,
                                     context_events=context_events)
        obag = OutputBag(out) if out is not None else None
        n_out = 0
        writer = None
        encoding = None
        frame_id = ""
        first_stamp = None
        last_input = None
        n_in = 0
        interp_s = 0.0
        topics = [img_info.name, ev_info.name]
        read_counts = dict.fromkeys(topics, 0)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=img_info.count + ev_info.count,
                unit="msg",
                desc="teto interpolate",
                file=sys.stderr,
                dynamic_ncols=True,
            )

        stamps: list[int] = []  # of the input frames used
        last_log = None  # bag time of the last message read
        pending: list = []  # video frames held until the frame rate is known

        def emit(frames) -> None:
            nonlocal writer, last_input, n_out
            for f in frames:
                n_out += 1
                if obag is not None:
                    obag.write_image(f.image, encoding, f.stamp_ns, frame_id)
                if on_frame is not None:
                    on_frame(f, encoding, frame_id)
                if video is None:
                    continue
                pending.append(f)
                if writer is None:
                    if len(stamps) < 2:
                        continue
                    fps = factor * 1e9 / (stamps[1] - stamps[0])
                    writer = H264Writer(video, fps, side_by_side=side_by_side)
                for g in pending:
                    rgb = to_rgb(g.image, encoding)
                    if not g.interpolated:
                        last_input = rgb
                    writer.add(rgb, g.stamp_ns, last_input)
                pending.clear()

        interrupted = None
        try:
            for tname, _, t_log, msg in reader.messages(topics, on_error="skip"):
                if stop is not None and stop.requested:  # the last message is done: stop
                    interrupted = {"signal": stop.name,
                                   "messages_read": int(sum(read_counts.values())),
                                   **bag_time_reached(last_log,
                                                      getattr(reader, "start_ns", None)),
                                   "input_frames_used": n_in}
                    break
                last_log = int(t_log)
                read_counts[tname] += 1
                if bar is not None:
                    bar.update(1)
                if tname == ev_info.name:
                    d = decoder.decode_message(msg)
                    pipe.push_events(d.events, decoder.width, decoder.height)
                else:
                    stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(
                        msg.header.stamp.nanosec
                    )
                    first_stamp = stamp if first_stamp is None else first_stamp
                    rel = (stamp - first_stamp) / 1e9
                    if start_s is not None and rel < start_s:
                        continue
                    if duration_s is not None and rel > (start_s or 0.0) + duration_s:
                        continue
                    if msg.encoding not in ENCODINGS:
                        raise VfiError(
                            f"{reader.path}: {tname} image {n_in} has encoding "
                            f"{msg.encoding!r}; supported: {', '.join(ENCODINGS)}"
                        )
                    if encoding is None:
                        encoding, frame_id = msg.encoding, str(msg.header.frame_id or "")
                    elif msg.encoding != encoding:
                        raise VfiError(
                            f"{reader.path}: {tname} image {n_in} has encoding "
                            f"{msg.encoding!r}, the first had {encoding!r}"
                        )
                    emit(pipe.push_frame(image_to_array(msg), stamp, where=f"{tname} "))
                    stamps.append(stamp)
                    n_in += 1
                c = time.perf_counter()
                emit(pipe.process_ready())
                interp_s += time.perf_counter() - c
            c = time.perf_counter()
            if n_in < 2 and interrupted is None:
                raise VfiError(
                    f"{reader.path}: {n_in} image(s) on {img_info.name} in the chosen "
                    "range: interpolation needs at least two"
                )
            if interrupted is None:
                emit(pipe.finish())
            interp_s += time.perf_counter() - c
            read = reader.read_report(read_counts if interrupted is None else None)
            # nothing is written when stopped before the first frame was complete
            out_path, video_path = close_outputs(bool(n_out or interrupted is None), obag, writer)
        except BaseException:
            abort_outputs(obag, writer)
            raise
        finally:
            if bar is not None:
                bar.close()
            interp.close()
    wall = time.perf_counter() - wall0
    new = n_out - n_in
    return {
        "bag": str(bag),
        "out": str(out_path) if out_path else None,
        "video": str(video_path) if video_path else None,
        "image_topic": img_info.name,
        "event_topic": ev_info.name,
        "encoding": encoding,
        "backend": backend,
        "factor": int(factor),
        "input_frames": n_in,
        "output_frames": n_out,
        "new_frames": new,
        "intervals": pipe.intervals_done,
        "events_in": int(decoder.events_total),
        "window_events": default_window_events(*(decoder.width or 1, decoder.height or 1)),
        "wall_s": wall,
        "interpolate_s": interp_s,
        "new_frames_per_s": new / interp_s if interp_s > 0 else None,
        "read": read,
        "interrupted": interrupted,
    }


def _run(args) -> int:
    opts = json.loads(args.backend_options) if args.backend_options else {}
    if not isinstance(opts, dict):
        raise ValueError(f"--backend-options must be a JSON object, got {args.backend_options!r}")
    s = run_interpolate(
        args.bag,
        args.out,
        args.factor,
        video=args.video,
        side_by_side=args.side_by_side,
        backend=args.backend,
        backend_options=opts,
        images_topic=args.images_topic,
        events_topic=args.events_topic,
        start_s=args.start,
        duration_s=args.duration,
        progress=not args.no_progress,
        stop=args.stop_request,
    )
    if s["interrupted"]:
        print(interrupted_line("interpolate", s, f"{s['output_frames']} frames"),
              file=sys.stderr)
    if args.json:
        print(json.dumps(s, indent=1, default=str))
    else:
        print(
            f"teto interpolate: {s['input_frames']} -> {s['output_frames']} frames "
            f"(x{s['factor']}, {s['backend']}) from {s['image_topic']} + {s['event_topic']} "
            f"-> {s['out']}"
            + (f", video {s['video']}" if s["video"] else "")
        )
        if s["new_frames_per_s"]:
            print(f"  {s['new_frames']} new frames, {s['new_frames_per_s']:.1f} new frames/s")
    sys.stdout.flush()
    return partial.finish(s["read"], args.allow_partial, "interpolate")


def register(sub) -> None:
    """Add ``teto interpolate`` to the ``teto`` command."""
    p = sub.add_parser(
        "interpolate",
        help="interpolate a bag's camera images with its events "
        "(K times the frame rate) into a bag and a video",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "bag", help="input bag (rosbag2 dir, .db3, .mcap, ROS 1 .bag) or a dataset sequence"
    )
    p.add_argument(
        "--out", required=True, help="output bag: NAME.mcap (single file) or a rosbag2 directory"
    )
    p.add_argument(
        "--factor",
        type=int,
        required=True,
        help="K: output frames per input frame interval (K - 1 new frames between each pair)",
    )
    p.add_argument("--video", help="also write the frames as H.264 MP4 at the new rate")
    p.add_argument(
        "--side-by-side",
        action="store_true",
        help="video: the input (repeated) beside the interpolated frames",
    )
    p.add_argument(
        "--backend",
        default="splat",
        help="splat (default, events, weight-free), "
        "blend, frame_flow, nearest, or diffusion (TETO-VFI, needs weights)",
    )
    p.add_argument("--backend-options", help="backend options as a JSON object")
    p.add_argument("--images-topic", help="image topic (default: the bag's only Image topic)")
    p.add_argument("--events-topic", help="event topic (default: the bag's only event topic)")
    p.add_argument(
        "--start", type=float, help="skip images stamped less than S s after the first image"
    )
    p.add_argument("--duration", type=float, help="use the images within D s after --start")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    partial.add_allow_partial(p)
    from teto_ros.cli import StopRequest

    p.set_defaults(func=_run, stop_request=StopRequest())
