"""``teto track BAG --out OUT.mcap``: the tracker offline, on the same core pipeline as the node.

``BAG`` may also be a dataset sequence (:func:`teto_ros.datasets.open_source`), streamed as
the same event messages.

Reads the bag's event topic (and an image topic for overlays, if any), runs
:class:`teto_ros.motion.pipeline.TrackingPipeline` on the event-time clock without dropping
anything, and writes the node's topics (``/tracker_node/flow`` 32FC2, ``.../flow_viz``,
``.../motion_mask``, ``.../tracks`` PointCloud2, ``.../tracks_markers``, ``.../tracks_viz``,
``.../event_frame``, ``/diagnostics``) with the same message types and stamps into a bag:
``OUT.mcap`` gives one MCAP file, any other name a rosbag2 directory. ``--video OUT.mp4``
also writes the side-by-side overlay video (events | tracks | flow).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from teto_ros.commands import partial
from teto_ros.contract.diagnostics import DiagnosticsReporter
from teto_ros.contract.downsample import check_downsample
from teto_ros.contract.errors import ConversionError
from teto_ros.contract.messages import (
    RosbagsFactory,
    image_to_rgb,
)
from teto_ros.contract.output import OutputSink, encode_output
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.contract.topics import OUTPUT_TOPICS
from teto_ros.io.atomic import abort_outputs, close_outputs, make_temp_dir
from teto_ros.contract.params import PARAMS, PipelineConfig
from teto_ros.motion.pipeline import TrackingPipeline
from teto_ros.io.yamlfile import read_yaml

IMAGE_TYPES = ("sensor_msgs/msg/Image",)


def default_params_file() -> Path | None:
    """config/tracker.yaml of a source checkout, or the installed share/teto_ros/config one."""
    here = Path(__file__).resolve().parents[2] / "config" / "tracker.yaml"
    if here.is_file():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        p = Path(get_package_share_directory("teto_ros")) / "config" / "tracker.yaml"
        return p if p.is_file() else None
    except Exception:
        return None


def load_params(path: str | os.PathLike | None) -> dict[str, Any]:
    """The ``ros__parameters`` of the tracker YAML (any node name key)."""
    if path is None:
        return {}
    p = Path(path)
    data = read_yaml(p, "tracker parameter file")
    for key in ("tracker_node", "/tracker_node", "/**"):
        if isinstance(data.get(key), dict) and "ros__parameters" in data[key]:
            return dict(data[key]["ros__parameters"] or {})
    if len(data) == 1:
        (v,) = data.values()
        if isinstance(v, dict) and "ros__parameters" in v:
            return dict(v["ros__parameters"] or {})
    raise ValueError(f"{p}: no tracker_node: ros__parameters: section")


class _OutputBag(OutputSink):
    """The node's topics into a bag (:func:`encode_output` writes each output here); a
    ``.mcap`` target becomes a single file (atomic)."""

    def __init__(self, out: str | os.PathLike, node: str, marker_scale: float = 0.001,
                 downsample: int = 1) -> None:
        from teto_ros.io.bags import BagWriter

        self.out = Path(out)
        if not self.out.parent.is_dir():
            raise FileNotFoundError(f"output directory {self.out.parent} does not exist")
        self.single = self.out.suffix == ".mcap"
        self._tmp = self.writer = None
        try:  # a stop signal or an error while setting up leaves nothing behind
            if self.single:
                self._tmp = make_temp_dir(self.out)  # temporaries of killed runs are removed
                self.writer = BagWriter(self._tmp / "bag", storage="mcap")
            else:
                self.writer = BagWriter(self.out, storage="mcap", overwrite=True)
            # message objects (the bytes the node publishes for ~/tracks_markers, as it does)
            super().__init__(RosbagsFactory(self.writer.typestore), marker_scale=marker_scale,
                             downsample=downsample)
            self.topics = {t.name: f"/{node}/{t.name}" for t in OUTPUT_TOPICS}
            for t in OUTPUT_TOPICS:
                self.writer.add_topic(self.topics[t.name], t.msgtype, qos="reliable")
            self.writer.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray",
                                  qos="reliable")
        except BaseException:
            self.abort()
            raise

    def put(self, name: str, t_ns: int, msg: Any) -> None:
        self.write(name, t_ns, msg)

    def write(self, name: str, t_ns: int, msg: Any) -> None:
        self.writer.write(self.topics.get(name, name), max(int(t_ns), 0), msg)

    def close(self) -> Path:
        path = self.writer.close()
        if self.single:
            files = list(Path(path).glob("*.mcap"))
            os.replace(files[0], self.out)
            shutil.rmtree(self._tmp, ignore_errors=True)
        return self.out

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)


def pipeline_config(params: dict[str, Any], backend: str | None = None, rate: float | None = None,
                    overrides: dict[str, Any] | None = None) -> PipelineConfig:
    """The pipeline configuration of a run: the parameter file's pipeline parameters, then
    ``--backend`` / ``--rate``, then ``overrides``.

    Args:
        params: the ``ros__parameters`` of the tracker YAML (node parameters are ignored).
        backend: motion backend, or None to keep the file's.
        rate: output rate in Hz of event time, or None.
        overrides: further pipeline parameters.

    Returns:
        The validated :class:`PipelineConfig`.
    """
    values = {k: v for k, v in params.items() if k in PARAMS}
    if backend is not None:
        values["backend"] = backend
    if rate is not None:
        values["rate_hz"] = float(rate)
    values.update(overrides or {})
    return PipelineConfig.from_mapping(values)


def pick_image_topic(reader: Any, image_topic: str | None) -> str | None:
    """The overlay image topic: ``image_topic`` (checked), none for "" / "none", else the
    bag's first sensor_msgs/Image topic (or None)."""
    if image_topic in ("", "none"):
        return None
    if image_topic is not None:
        info = reader.topic(image_topic)
        if info.msgtype not in IMAGE_TYPES:
            raise ValueError(f"{reader.path}: image topic {image_topic} has type {info.msgtype}")
        return image_topic
    imgs = [t for t in reader.topics if t.msgtype in IMAGE_TYPES]
    return imgs[0].name if imgs else None


class _Replay:
    """One pass over the bag: messages into the pipeline, every due output into the bag."""

    def __init__(self, pipeline: TrackingPipeline, obag: _OutputBag, composer: Any, node: str,
                 max_outputs: int | None) -> None:
        self.pipeline, self.obag, self.composer = pipeline, obag, composer
        self.max_outputs = max_outputs
        self.diag = DiagnosticsReporter(f"{node}: tracking")
        self.next_diag: int | None = None
        self.n_out = 0

    def done(self) -> bool:
        return self.max_outputs is not None and self.n_out >= self.max_outputs

    def image(self, msg: Any) -> None:
        try:
            self.pipeline.set_image(image_to_rgb(msg), stamp_to_ns(msg.header.stamp))
        except ConversionError:
            self.pipeline.pipeline_faults["bad_image"] += 1

    def events(self, msg: Any) -> None:
        obag = self.obag
        if not obag.frame_id:
            obag.frame_id = str(getattr(getattr(msg, "header", None), "frame_id", "") or "")
        self.pipeline.push_message(msg)
        for o in self.pipeline.iter_due():
            encode_output(o, obag)
            if self.composer is not None:
                self.composer.add([o.event_frame, o.tracks_viz, o.flow_viz])
            self.n_out += 1
            if self.next_diag is None or o.t_sensor_ns >= self.next_diag:
                self.diagnostics(o.t_ros_ns)  # 1 Hz of event time, like the node's timer
                self.next_diag = o.t_sensor_ns + 1_000_000_000
            if self.done():
                break

    def diagnostics(self, t_ros_ns: int) -> None:
        p = self.pipeline
        level, message, vals = self.diag.values(p.stats(), 1.0, None, p.last_error)
        self.obag.write("/diagnostics", t_ros_ns, self.diag.message(
            self.obag.factory, t_ros_ns, self.obag.frame_id or "event_camera", level, message,
            vals))

    def no_output_error(self, reader: Any, topic: str, config: PipelineConfig) -> ValueError:
        """Why nothing came out (last error, or events ending before the first output was due)."""
        p = self.pipeline
        stats = p.stats()
        why = f" (last error: {p.last_error})" if p.last_error else ""
        due, t_last = p.next_due_sensor_ns, p.buffer.t_last
        if not why and due is not None and t_last is not None and t_last < due:
            why = (f"; the events end {(due - t_last) / 1e6:.1f} ms of event time before the "
                   f"first output is due (one period, {1e3 / config.rate_hz:.1f} ms at --rate "
                   f"{config.rate_hz:g}, after the first event)")
        return ValueError(f"{reader.path}: no output was produced from {topic}: "
                          f"{stats['events_in']} events in {stats['messages']} messages{why}")


def run_track(
    bag: str | os.PathLike,
    out: str | os.PathLike,
    backend: str | None = None,
    rate: float | None = None,
    video: str | os.PathLike | None = None,
    topic: str | None = None,
    image_topic: str | None = None,
    params_file: str | os.PathLike | None = "default",
    overrides: dict[str, Any] | None = None,
    node: str = "tracker_node",
    progress: bool = True,
    max_outputs: int | None = None,
    stop: Any = None,
) -> dict[str, Any]:
    """Run the pipeline over ``bag`` and write the node's topics to ``out``.

    Args:
        bag: input bag (rosbag2 directory, .db3, .mcap or ROS 1 .bag) or a dataset sequence
            (:func:`teto_ros.datasets.open_source`).
        out: output bag: ``NAME.mcap`` (one file) or a rosbag2 directory.
        backend: motion backend (default: the parameter file's).
        rate: output rate in Hz of event time (default: the parameter file's).
        video: also write the overlay video here (mp4).
        topic: event topic (default: the bag's only one).
        image_topic: overlay image topic ("none": off; default: the first Image topic).
        params_file: tracker parameter YAML; "default" = config/tracker.yaml, None = none.
        overrides: further pipeline parameters.
        node: node name of the output topics (``/NODE/flow``, ...).
        progress: show a progress bar on stderr.
        max_outputs: stop after this many outputs.
        stop: a :class:`teto_ros.cli.StopRequest` (anything with ``requested`` and ``name``):
            once requested (SIGINT / SIGTERM), the run stops after the current message and
            writes the outputs completed so far; the summary's ``interrupted`` says so.

    Returns:
        A summary dict (outputs, messages written, events, faults, wall time, latencies;
        ``interrupted``: None, or the signal, messages read and times reached).

    Raises:
        ValueError: bad parameters or topics, or no output at all (with the reason).
        FileNotFoundError: a missing input, parameter file or output directory.
    """
    from teto_ros.eval.report import VIDEO_LABELS, VideoComposer
    from teto_ros.datasets import open_source
    from teto_ros.io.bags import pick_event_topic

    params = load_params(default_params_file() if params_file == "default" else params_file)
    config = pipeline_config(params, backend, rate, overrides)
    wall0 = time.perf_counter()
    with open_source(bag) as reader:
        ev = pick_event_topic(reader, topic)
        img_topic = pick_image_topic(reader, image_topic)
        pipeline = TrackingPipeline(config)
        pipeline.want_flow_ref = False  # like the node: the output topics hold no accumulated flow
        obag = _OutputBag(out, node, marker_scale=float(params.get("marker_scale", 0.001)),
                          downsample=check_downsample(params.get("image_downsample", 1)))
        composer = bar = None
        try:  # from here on a stop signal or an error discards the output (nothing left behind)
            composer = VideoComposer(video, config.rate_hz, VIDEO_LABELS) if video else None
            replay = _Replay(pipeline, obag, composer, node, max_outputs)
            topics = [ev.name] + ([img_topic] if img_topic else [])
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=sum(reader.topic(t).count for t in topics), unit="msg",
                           desc="teto track", file=sys.stderr, dynamic_ncols=True)
            read_counts = dict.fromkeys(topics, 0)
            interrupted, t_log = None, None
            for tname, _, t_log, msg in reader.messages(topics, on_error="skip"):
                read_counts[tname] += 1
                if bar is not None:
                    bar.update(1)
                if tname == img_topic:
                    replay.image(msg)
                else:
                    replay.events(msg)
                    if replay.done():
                        break
                if stop is not None and stop.requested:  # the message is done: stop here
                    interrupted = _interruption(stop, read_counts, t_log, pipeline,
                                                getattr(reader, "start_ns", None))
                    break
            stats = pipeline.stats()
            if pipeline.last_sensor_ns is not None:
                replay.diagnostics(pipeline.last_ros_ns)
            if replay.n_out == 0 and interrupted is None:
                raise replay.no_output_error(reader, ev.name, config)
            counts = obag.writer.counts
            whole = max_outputs is None and interrupted is None
            read = reader.read_report(read_counts if whole else None)
            # nothing is written when stopped before the first output
            out_path, video_path = close_outputs(replay.n_out > 0, obag, composer)
        except BaseException:
            abort_outputs(obag, composer)
            raise
        finally:
            if bar is not None:
                bar.close()
    wall = time.perf_counter() - wall0
    n_out = replay.n_out
    return {
        "bag": str(bag),
        "out": str(out_path) if out_path else None,
        "video": str(video_path) if video_path else None,
        "event_topic": ev.name,
        "image_topic": img_topic,
        "backend": stats["backend"],
        "rate_hz": config.rate_hz,
        "outputs": n_out,
        "messages_written": counts,
        "events_in": stats["events_in"],
        "lost_messages": stats["lost_messages"],
        "faults": stats["faults"],
        "wall_s": wall,
        "outputs_per_s_wall": n_out / wall if wall > 0 else None,
        "latency_ms": {k: stats[f"latency_{k}"]
                       for k in ("stack", "estimate", "mask", "render", "total")},
        "read": read,
        "interrupted": interrupted,
        "last_error": pipeline.last_error,
    }


def _interruption(stop: Any, read_counts: dict[str, int], t_log: int | None,
                  pipeline: TrackingPipeline, start_ns: int | None) -> dict[str, Any]:
    """What a stopped run reached: the signal, messages read, the bag time of the last one
    (and its offset from the bag's start) and the event / ROS time of the last output."""
    return {"signal": stop.name, "messages_read": int(sum(read_counts.values())),
            **bag_time_reached(t_log, start_ns),
            "event_time_reached_ns": pipeline.last_sensor_ns,
            "ros_time_reached_ns": pipeline.last_ros_ns}


def bag_time_reached(t_log: int | None, start_ns: int | None) -> dict[str, Any]:
    """``bag_time_reached_ns`` (the log time of the last message read) and
    ``bag_offset_s`` (seconds after the bag's start) of an interrupted run.

    Args:
        t_log: the last message's log time, or None (none read).
        start_ns: the bag's start time, or None (unknown).

    Returns:
        The two fields (None where unknown).
    """
    off = None if t_log is None or start_ns is None else round((t_log - start_ns) / 1e9, 3)
    return {"bag_time_reached_ns": None if t_log is None else int(t_log), "bag_offset_s": off}


def interrupted_line(command: str, s: dict[str, Any], what: str) -> str:
    """The stderr line of a run stopped by a signal (``teto track`` / ``teto interpolate``).

    Args:
        command: the command's name.
        s: its summary (``interrupted``, ``out``).
        what: what was written, e.g. ``"12 outputs"``.

    Returns:
        One line.
    """
    i = s["interrupted"]
    t = i.get("bag_offset_s")
    at = f", {t:.3f} s into the bag" if t is not None else ""
    done = (f"wrote {what} completed before it to {s['out']}" if s.get("out")
            else f"nothing was complete yet: no output written ({what})")
    return (f"teto {command}: interrupted by {i['signal']} after {i['messages_read']} "
            f"messages{at}; {done}")


def _run(args) -> int:
    overrides = {}
    if args.checkpoint:
        overrides["checkpoint"] = args.checkpoint
    s = run_track(args.bag, args.out, backend=args.backend, rate=args.rate, video=args.video,
                  topic=args.topic,
                  image_topic=args.image_topic, params_file=args.params or "default",
                  overrides=overrides,
                  progress=not args.no_progress, max_outputs=args.max_outputs,
                  stop=args.stop_request)
    if s["interrupted"]:
        print(interrupted_line("track", s, f"{s['outputs']} outputs"), file=sys.stderr)
    if args.json:
        print(json.dumps(s, indent=1, default=str))
    elif s["outputs"]:
        print(f"teto track: {s['outputs']} outputs ({s['backend']}, {s['rate_hz']:g} Hz event "
              f"time) from {s['event_topic']} -> "
              f"{s['out']}" + (f", video {s['video']}" if s["video"] else ""))
        print(f"  {s['events_in']} events, {s['outputs_per_s_wall']:.1f} outputs/s wall, estimate "
              f"p50 {s['latency_ms']['estimate']['p50_ms']:.1f} ms, lost messages "
              f"{s['lost_messages']}")
    sys.stdout.flush()
    failed = {k: v for k, v in s["faults"].items() if k.startswith("estimator:")}
    rc = partial.finish(s["read"], args.allow_partial, "track",
                        faults={k: v for k, v in s["faults"].items() if k not in failed})
    if failed:  # outputs that were due but not computed: the result has holes
        kind = "warning" if args.allow_partial else "error"
        print(f"teto track: {kind}: {sum(failed.values())} output(s) failed in the estimator "
              f"and are missing ({', '.join(f'{k} {v}' for k, v in sorted(failed.items()))}; "
              f"last: {s['last_error']})"
              + ("" if args.allow_partial else "; pass --allow-partial to accept the rest"),
              file=sys.stderr)
        if not args.allow_partial:
            rc = partial.EXIT_INCOMPLETE
    return rc


def register(sub) -> None:
    """Add the ``track`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser("track", help="run the tracker offline on a bag, writing the node's topics "
                                     "to a bag",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("bag", help="input bag (rosbag2 dir, .db3, .mcap, ROS 1 .bag) or a dataset "
                   "sequence (dataset:LAYOUT:FOLDER, or a folder in a recognised layout)")
    p.add_argument("--out", required=True, help="output bag: NAME.mcap (single file) or a rosbag2 "
                                                "directory")
    p.add_argument("--backend", help="motion backend (default: from the parameter file, "
                                     "'classical')")
    p.add_argument("--rate", type=float, help="output rate in Hz of event time (default 30)")
    p.add_argument("--video", help="also write an overlay video (events | tracks | flow), mp4")
    p.add_argument("--topic", help="event topic (default: the bag's only event topic)")
    p.add_argument("--image-topic", help="image topic for overlays (default: the first Image "
                                         "topic; 'none': off)")
    p.add_argument("--params", help="tracker parameter YAML (default: config/tracker.yaml)")
    p.add_argument("--checkpoint", help="TETO checkpoint (backend teto)")
    p.add_argument("--max-outputs", type=int, help="stop after this many outputs")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    partial.add_allow_partial(p)
    from teto_ros.cli import StopRequest

    p.set_defaults(func=_run, stop_request=StopRequest())
