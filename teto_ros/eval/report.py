"""Read a bag of tracker outputs, render the overlay video and score it (ROS-free).

Used by ``scripts/demo.sh`` (on the bag the recorder wrote from the live node) and by
``teto track`` (on its own output bag); both hold the same topics and message types:
``/<node>/flow`` (32FC2), ``/<node>/tracks`` (PointCloud2), ``/<node>/event_frame``,
``/<node>/tracks_viz``, ``/<node>/flow_viz`` (rgb8), ``/<node>/motion_mask`` (mono8),
``/diagnostics``.

Accuracy against a simulated bag's ground truth (``teto_ros.sim.load_ground_truth``):
output stamps are ROS times; they are mapped back to sensor time with the node's
``sensor_to_ros_offset_ns`` diagnostic (the TimeSync offset). Flow: each ``~/flow`` message
is the flow from the previous output time to its own, compared with ``gt.flow(t_prev, t)``
(EPE over all pixels and over the moving-object mask at ``t_prev``). Tracks: each track id
is a query at the first output it appears in; TAP-Vid metrics (query_first) over the later
output times, a track that has disappeared counting as predicted-occluded.

``python -m teto_ros.eval.report BAG [--gt SIM_BAG] [--video OUT.mp4] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from teto_ros.contract.messages import cloud_to_records, image_to_array
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.io.atomic import PendingFile


class ReportError(ValueError):
    """The bag does not hold tracker outputs (or is unreadable)."""


# --------------------------------------------------------------------------- video


class VideoComposer(PendingFile):
    """Side-by-side panels -> mp4 (cv2.VideoWriter, mp4v), written atomically on close."""

    def __init__(self, path: str | os.PathLike, fps: float, labels: tuple[str, ...] = ()) -> None:
        self.fps = float(fps)
        self.labels = labels
        self._writer = None
        self._size: tuple[int, int] | None = None
        self.frames = 0
        if not Path(path).parent.is_dir():
            raise ReportError(f"video {Path(path)}: directory {Path(path).parent} does not exist")
        super().__init__(path, ".mp4")

    def add(self, panels: list[np.ndarray | None]) -> None:
        import cv2

        h = max((p.shape[0] for p in panels if p is not None), default=0)
        if h == 0:
            return
        tiles = []
        for i, p in enumerate(panels):
            if p is None:
                ref = next(q for q in panels if q is not None)
                p = np.zeros((h, ref.shape[1], 3), np.uint8)
            if p.ndim == 2:
                p = np.repeat(p[..., None], 3, axis=2)
            if p.shape[0] != h:
                p = cv2.resize(p, (int(round(p.shape[1] * h / p.shape[0])), h))
            p = np.ascontiguousarray(p[..., ::-1])  # RGB -> BGR
            if i < len(self.labels):
                cv2.putText(p, self.labels[i], (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                            (255, 255, 255), 2,
                            cv2.LINE_AA)
            tiles.append(p)
        frame = np.hstack(tiles)
        if frame.shape[1] % 2:
            frame = np.pad(frame, ((0, 0), (0, 1), (0, 0)))
        if frame.shape[0] % 2:
            frame = np.pad(frame, ((0, 1), (0, 0), (0, 0)))
        if self._writer is None:
            self._size = (frame.shape[1], frame.shape[0])
            self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                                           self.fps, self._size)
            if not self._writer.isOpened():
                raise ReportError(f"cannot open a video writer for {self.path} (mp4v)")
        elif (frame.shape[1], frame.shape[0]) != self._size:
            frame = cv2.resize(frame, self._size)
        self._writer.write(frame)
        self.frames += 1

    def _opened(self) -> bool:
        return self._writer is not None

    def _finish(self) -> None:
        self._writer.release()


VIDEO_PANELS = ("event_frame", "tracks_viz", "flow_viz")
VIDEO_LABELS = ("events", "tracks", "flow")


# --------------------------------------------------------------------------- reading


def _find_node_ns(topics: list[str]) -> str:
    cands = sorted({t.rsplit("/", 1)[0] for t in topics if t.endswith("/flow")
                    or t.endswith("/tracks")})
    if not cands:
        raise ReportError(f"no tracker outputs (…/flow, …/tracks) among topics {topics}")
    return cands[0]


def read_outputs(bag: str | os.PathLike, video: str | os.PathLike | None = None, fps: float = 30.0,
                 keep_flow: bool = True) -> dict[str, Any]:
    """Stream the bag once: counts and stamps per topic, flows, tracks, last diagnostics;
    optionally write the side-by-side video from the rendered image topics."""
    from teto_ros.io.bags import open_bag

    with open_bag(bag) as reader:
        names = [t.name for t in reader.topics]
        ns = _find_node_ns(names)
        counts = {t.name: t.count for t in reader.topics}
        stamps: dict[str, list[int]] = defaultdict(list)
        flows: dict[int, np.ndarray] = {}
        tracks: dict[int, np.ndarray] = {}
        diags: list[dict[str, str]] = []
        frames: dict[int, dict[str, np.ndarray]] = defaultdict(dict)
        composer = VideoComposer(video, fps, VIDEO_LABELS) if video else None
        panels = [p for p in VIDEO_PANELS if f"{ns}/{p}" in counts]
        flushed = -1
        try:
            for topic, _, _, msg in reader.messages():
                if topic == "/diagnostics":
                    for st in msg.status:
                        diags.append({kv.key: kv.value for kv in st.values})
                    continue
                if not topic.startswith(ns + "/"):
                    continue
                name = topic[len(ns) + 1:]
                if name == "tracks_markers":  # MarkerArray has no header
                    if msg.markers:
                        stamps[name].append(stamp_to_ns(msg.markers[0].header.stamp))
                    continue
                t = stamp_to_ns(msg.header.stamp)
                stamps[name].append(t)
                if name == "flow" and keep_flow:
                    flows[t] = image_to_array(msg)
                elif name == "tracks":
                    tracks[t] = cloud_to_records(msg)
                elif composer is not None and name in VIDEO_PANELS and t > flushed:
                    frames[t][name] = image_to_array(msg)
                    # a frame is written once all its panels are in (recorders interleave topics);
                    # older incomplete frames are written first, in stamp order
                    if all(p in frames[t] for p in panels):
                        for s in sorted(k for k in frames if k <= t):
                            composer.add([frames[s].get(p) for p in VIDEO_PANELS])
                            del frames[s]
                        flushed = t
            if composer is not None:
                for s in sorted(frames):
                    composer.add([frames[s].get(p) for p in VIDEO_PANELS])
                video_path = composer.close()
                video_frames = composer.frames
            else:
                video_path, video_frames = None, 0
        except BaseException:
            if composer is not None:
                composer.abort()
            raise
    return {"node": ns, "counts": counts, "stamps": dict(stamps), "flows": flows, "tracks": tracks,
            "diagnostics": diags, "video": str(video_path) if video_path else None,
            "video_frames": video_frames}


def _diag_float(diags: list[dict[str, str]], key: str) -> float | None:
    for d in reversed(diags):
        if key in d and d[key] not in ("None", "nan", ""):
            try:
                return float(d[key])
            except ValueError:
                return None
    return None


# --------------------------------------------------------------------------- accuracy


def evaluate(outputs: dict[str, Any], gt: Any, offset_ns: int | None = None) -> dict[str, Any]:
    """Flow EPE and TAP metrics of the outputs against simulator ground truth."""
    from teto_ros.eval.flow import flow_report, mean_reports
    from teto_ros.eval.tap import tap_metrics

    if offset_ns is None:
        off = _diag_float(outputs["diagnostics"], "sensor_to_ros_offset_ns")
        if off is None:
            raise ReportError("no sensor_to_ros_offset_ns in /diagnostics: cannot map stamps to "
                              "sensor time")
        offset_ns = int(off)
    res: dict[str, Any] = {"sensor_to_ros_offset_ns": int(offset_ns)}

    def inside(t):
        return gt.t_start_ns <= t <= gt.t_end_ns

    # ---- flow
    ts = sorted(outputs["flows"])
    rep_all, rep_mask = [], []
    for t0, t1 in zip(ts[:-1], ts[1:]):
        s0, s1 = t0 - offset_ns, t1 - offset_ns
        if not (inside(s0) and inside(s1)):
            continue
        pred = outputs["flows"][t1]
        if pred.shape[:2] != (gt.height, gt.width):
            raise ReportError(f"flow is {pred.shape[1]}x{pred.shape[0]}, ground truth "
                              f"{gt.width}x{gt.height}")
        r = flow_report(pred, gt.flow(s0, s1), mask=gt.moving_mask(s0))
        rep_all.append(r["all"])
        rep_mask.append(r["mask"])
    res["flow"] = {"pairs": len(rep_all), "all": mean_reports(rep_all),
                   "moving": mean_reports(rep_mask)}

    # ---- tracks
    tt = sorted(t for t in outputs["tracks"] if inside(t - offset_ns))
    if len(tt) >= 2:
        index = {t: k for k, t in enumerate(tt)}
        first: dict[int, tuple[int, float, float]] = {}
        for t in tt:
            rec = outputs["tracks"][t]
            for i, x, y in zip(rec["id"].tolist(), rec["x"].tolist(), rec["y"].tolist()):
                if i not in first:
                    first[i] = (index[t], x, y)
        ids = sorted(first)
        n, nt = len(ids), len(tt)
        row = {i: k for k, i in enumerate(ids)}
        pred = np.full((n, nt, 2), np.nan)
        pvis = np.zeros((n, nt), bool)
        for t in tt:
            rec = outputs["tracks"][t]
            k = index[t]
            rows = np.array([row[i] for i in rec["id"].tolist()], np.int64)
            if rows.size:
                pred[rows, k, 0] = rec["x"]
                pred[rows, k, 1] = rec["y"]
                pvis[rows, k] = rec["visible"] > 0 if "visible" in rec.dtype.names else True
        qf = np.array([first[i][0] for i in ids], np.int64)
        gxy = np.zeros((n, nt, 2))
        gvis = np.zeros((n, nt), bool)
        times = np.array(tt, np.int64) - offset_ns
        for f in np.unique(qf):
            sel = np.flatnonzero(qf == f)
            xy0 = np.array([[first[ids[s]][1], first[ids[s]][2]] for s in sel])
            g, v = gt.tracks(xy0, int(times[f]), times)
            gxy[sel], gvis[sel] = g, v
        # a query is only meaningful if GT sees it at its query time
        ok = gvis[np.arange(n), qf]
        m = tap_metrics(qf[ok], gxy[ok], gvis[ok], np.nan_to_num(pred[ok], nan=-1e6), pvis[ok])
        m["queries"] = int(ok.sum())
        m["frames"] = nt
        res["tap"] = m
    else:
        res["tap"] = {"queries": 0, "frames": len(tt)}
    return res


def summarize(bag: str | os.PathLike, gt_dir: str | os.PathLike | None = None,
              video: str | os.PathLike | None = None, fps: float = 30.0) -> dict[str, Any]:
    """Messages per topic, output rate, latencies (from /diagnostics), accuracy, video."""
    out = read_outputs(bag, video=video, fps=fps, keep_flow=gt_dir is not None)
    flow_st = sorted(out["stamps"].get("flow", []))
    rate = None
    if len(flow_st) >= 2:
        rate = (len(flow_st) - 1) / ((flow_st[-1] - flow_st[0]) / 1e9)
    diags = out["diagnostics"]
    s: dict[str, Any] = {
        "bag": str(bag),
        "node": out["node"],
        "messages": out["counts"],
        "outputs": len(flow_st),
        "output_rate_hz_event_time": rate,
        "latency_ms": {
            k: {"p50": _diag_float(diags, f"{k}_latency_p50_ms"),
                "p95": _diag_float(diags, f"{k}_latency_p95_ms")}
            for k in ("end_to_end", "total", "decode", "stack", "estimate", "mask", "render")
        },
        "dropped_outputs": _diag_float(diags, "dropped_outputs"),
        "lost_messages": _diag_float(diags, "lost_messages"),
        "faults": _diag_float(diags, "faults"),
        "video": out["video"],
        "video_frames": out["video_frames"],
    }
    if gt_dir is not None:
        from teto_ros.sim import load_ground_truth

        s["accuracy"] = evaluate(out, load_ground_truth(gt_dir))
    return s


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable text of a :func:`summarize` result.

    Args:
        s: the summary dict.

    Returns:
        The text (several lines).
    """
    def f(v, spec=".2f"):
        return ("n/a" if v is None or (isinstance(v, float) and not np.isfinite(v))
                else format(v, spec))

    lines = [f"bag: {s['bag']} (node {s['node']})", "messages per topic:"]
    for k, v in sorted(s["messages"].items()):
        lines.append(f"  {k:40s} {v}")
    lines.append(f"outputs: {s['outputs']} at {f(s['output_rate_hz_event_time'])} Hz (event "
                 f"time); dropped {f(s['dropped_outputs'], '.0f')}, lost messages "
                 f"{f(s['lost_messages'], '.0f')}, faults {f(s['faults'], '.0f')}")
    lat = s["latency_ms"]
    lines.append(f"latency end-to-end p50 {f(lat['end_to_end']['p50'])} ms, p95 "
                 f"{f(lat['end_to_end']['p95'])} ms; estimate p50 {f(lat['estimate']['p50'])} ms, "
                 f"p95 {f(lat['estimate']['p95'])} ms")
    acc = s.get("accuracy")
    if acc:
        fl, tap = acc["flow"], acc["tap"]
        lines.append(f"flow EPE (all) {f(fl['all']['epe'], '.3f')} px, (moving objects) "
                     f"{f(fl['moving']['epe'], '.3f')} px over {fl['pairs']} output pairs")
        lines.append(f"tracks TAP delta_avg {f(tap.get('delta_avg'), '.3f')}, OA "
                     f"{f(tap.get('oa'), '.3f')}, AJ {f(tap.get('aj'), '.3f')} over "
                     f"{tap.get('queries', 0)} queries x {tap.get('frames', 0)} outputs")
    if s.get("video"):
        lines.append(f"video: {s['video']} ({s['video_frames']} frames)")
    return "\n".join(lines)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return str(o)


def main(argv: list[str] | None = None) -> int:
    """``python -m teto_ros.eval.report BAG``: print the summary of a recorded bag.

    Args:
        argv: the command line (None: ``sys.argv[1:]``).

    Returns:
        The exit code (1 for a bad bag or ground truth).
    """
    ap = argparse.ArgumentParser(prog="python -m teto_ros.eval.report",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("bag")
    ap.add_argument("--gt", help="simulated bag directory with ground_truth.json")
    ap.add_argument("--video", help="write the side-by-side overlay video here (mp4)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--json", action="store_true", help="print JSON instead of text")
    args = ap.parse_args(argv)
    try:
        s = summarize(args.bag, args.gt, args.video, args.fps)
    except (ValueError, FileNotFoundError) as exc:
        print(f"report: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(s, indent=1, default=_json_default) if args.json else format_summary(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
