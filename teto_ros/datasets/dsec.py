"""DSEC (Gehrig et al., RA-L 2021): events h5, rectification map, optical-flow PNGs, submissions.

Layout of one sequence as the download unpacks it::

    <seq>/events/left/events.h5        /events/{x,y,t,p}, /ms_to_idx, /t_offset (Blosc: needs
                                       hdf5plugin); t in µs relative to t_offset
    <seq>/events/left/rectify_map.h5   /rectify_map (H, W, 2) float32: raw pixel -> rectified
    <seq>/flow/forward/%06d.png        16-bit RGB: R = x, G = y as (v - 2^15) / 128 px, B = valid
    <seq>/flow/forward_timestamps.txt  "from_timestamp_us, to_timestamp_us" per PNG, '#' header
    <seq>/images/left/rectified/%06d.png  8-bit colour frames of the left *frame* camera
                                       (1440x1080, rectified: camRect1)
    <seq>/images/timestamps.txt        one time a line, µs on the events' clock (t + t_offset)
    <seq>/calibration/cam_to_cam.yaml  intrinsics camRect0 / camRect1 (camera_matrix
                                       [fx, fy, cx, cy]), extrinsics R_rect0, R_rect1, T_10

``ms_to_idx[k]`` is the index of the first event with ``t >= k`` ms, so a time window is read
with two small searches instead of loading the stream. The flow ground truth is given in the
rectified frame: evaluate events after :meth:`DsecEvents.rectify`. The benchmark's test split
lists the wanted flows in ``<seq>.csv`` (``from_timestamp_us, to_timestamp_us, file_index``);
:func:`write_submission` writes ``OUT/<seq>/<file_index:06d>.png`` in the same 16-bit code
(third channel 0, as the public submission writers leave it).

The frames come from another camera than the events (no beam splitter): :class:`DsecFrames`
maps them onto the rectified event camera (camRect0, 640x480) with the rotation-only
homography ``K_r1 R_rect1 R_10 R_rect0^T K_r0^-1`` of ``cam_to_cam.yaml`` (depth taken as
infinite, as DSEC-Det's ``ev_inf`` frames do). The translation between the two cameras is
ignored, so a point at depth Z is off by about ``f b / Z`` px (b: the baseline in T_10).
They line up with *rectified* events only: ``dataset:dsec_rect:SEQ`` streams both.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from teto_ros.datasets.source import (
    DEFAULT_PACKET_NS,
    DatasetError,
    DatasetSource,
    read_lines,
)
from teto_ros.datasets.frames import FrameFolder, check_count, frame_list, read_time_column
from teto_ros.events.types import EVENT_DTYPE
from teto_ros.io.atomic import atomic_file

__all__ = ["DsecError", "DsecEvents", "DsecFlowSequence", "DsecFrames", "FLOW_SCALE",
           "FLOW_OFFSET", "event_frame_homography",
           "decode_flow_png", "encode_flow_png", "read_flow_png", "write_flow_png",
           "read_flow_timestamps", "write_submission"]

#: DSEC's 16-bit flow code: v = flow * 128 + 2^15
FLOW_SCALE = 128.0
FLOW_OFFSET = 2**15
#: events read per chunk when streaming a whole recording
CHUNK_EVENTS = 1_000_000


class DsecError(DatasetError):
    """A DSEC file that cannot be read (names the file and the key)."""


# --------------------------------------------------------------------------- flow PNG codec


def encode_flow_png(flow, valid=None) -> np.ndarray:
    """The (H, W, 3) uint16 RGB code of a flow field (saturating at the uint16 range).

    Args:
        flow: (H, W, 2) (dx, dy) pixels.
        valid: (H, W) bool; default all valid.

    Returns:
        (H, W, 3) uint16: x code, y code, valid (0/1).
    """
    flow = np.asarray(flow, np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise DsecError(f"flow must be (H, W, 2), got {flow.shape}")
    code = np.empty(flow.shape[:2] + (3,), np.uint16)
    code[..., :2] = np.clip(np.rint(flow * FLOW_SCALE + FLOW_OFFSET), 0, 65535)
    code[..., 2] = 1 if valid is None else np.asarray(valid, bool)
    return code


def decode_flow_png(code) -> tuple[np.ndarray, np.ndarray]:
    """Flow and valid mask from the (H, W, 3) uint16 RGB code.

    Args:
        code: (H, W, 3) uint16 in RGB channel order.

    Returns:
        ``(flow (H, W, 2) float32, valid (H, W) bool)``.
    """
    code = np.asarray(code)
    flow = (code[..., :2].astype(np.float32) - FLOW_OFFSET) / FLOW_SCALE
    return flow, code[..., 2] > 0


def read_flow_png(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a DSEC flow PNG.

    Args:
        path: a 16-bit 3-channel PNG.

    Returns:
        ``(flow (H, W, 2) float32 px, valid (H, W) bool)``.
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DsecError(f"{path}: not a readable PNG (missing, truncated or corrupted)")
    if img.dtype != np.uint16 or img.ndim != 3 or img.shape[2] != 3:
        raise DsecError(f"{path}: a DSEC flow PNG is 16-bit with 3 channels, got {img.dtype} "
                        f"{img.shape}")
    return decode_flow_png(img[..., ::-1])  # OpenCV reads BGR


def write_flow_png(path: str | os.PathLike, flow, valid=None) -> Path:
    """Write a flow field as a DSEC 16-bit PNG (atomically).

    Args:
        path: target file.
        flow: (H, W, 2) pixels.
        valid: (H, W) bool (default all valid).

    Returns:
        The path written.
    """
    code = encode_flow_png(flow, valid)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(code[..., ::-1]))
    if not ok:
        raise DsecError(f"{path}: PNG encoding failed")
    with atomic_file(path) as f:
        f.write(buf.tobytes())
    return Path(path)


def read_flow_timestamps(path: str | os.PathLike) -> np.ndarray:
    """``forward_timestamps.txt`` or a test ``<seq>.csv`` as an (N, 2|3) int64 array (µs).

    Args:
        path: comma-separated text, ``#`` lines and a non-numeric header skipped.

    Returns:
        Rows ``(from_us, to_us[, file_index])``.
    """
    p = Path(path)
    lines = read_lines(p, DsecError, "flow time stamps")
    rows = []
    for n, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            rows.append([int(float(v)) for v in s.split(",")])
        except ValueError:
            if not rows:
                continue  # a header line
            raise DsecError(f"{p}:{n}: not comma-separated integers: {s[:40]!r}") from None
    if not rows or len({len(r) for r in rows}) != 1 or len(rows[0]) not in (2, 3):
        raise DsecError(f"{p}: expected rows of 2 or 3 comma-separated integers")
    return np.asarray(rows, np.int64)


#: the flow size DSEC's submission checker demands (H, W)
SUBMISSION_HW = (480, 640)


def write_submission(out_dir: str | os.PathLike, sequence: str, file_index: int, flow,
                     expected_hw: tuple[int, int] | None = SUBMISSION_HW) -> Path:
    """One benchmark submission PNG: ``OUT/<sequence>/<file_index:06d>.png``.

    Args:
        out_dir: the submission folder.
        sequence: the test sequence name (e.g. ``interlaken_00_b``).
        file_index: the ``file_index`` column of the sequence's csv.
        flow: (H, W, 2) predicted flow in pixels.
        expected_hw: the size the benchmark's checker demands (480, 640); None: any.

    Returns:
        The path written.
    """
    flow = np.asarray(flow)
    if expected_hw is not None and flow.shape[:2] != tuple(expected_hw):
        raise DsecError(f"{sequence} {int(file_index):06d}: submission flow is {flow.shape[:2]}, "
                        f"DSEC's checker wants {tuple(expected_hw)} (H, W)")
    return write_flow_png(Path(out_dir) / sequence / f"{int(file_index):06d}.png", flow,
                          valid=np.zeros(flow.shape[:2], bool))


# --------------------------------------------------------------------------- events


def _h5():
    try:
        import h5py
        import hdf5plugin  # noqa: F401  (registers the Blosc filter DSEC uses)
    except ImportError as exc:  # pragma: no cover - pinned in requirements.txt
        raise DsecError(f"reading DSEC needs h5py and hdf5plugin ({exc})") from None
    return h5py


class DsecEvents:
    """A DSEC ``events.h5`` opened for windowed reads (a context manager).

    Args:
        path: the events.h5 file.
        rectify_map: optional ``rectify_map.h5`` (applied by :meth:`rectify` and, when
            ``rectified=True``, to every read).
        rectified: rectify the events returned by :meth:`events_between` and streams.
        width: sensor width (DSEC: 640).
        height: sensor height (DSEC: 480).
    """

    def __init__(self, path: str | os.PathLike, rectify_map: str | os.PathLike | None = None,
                 rectified: bool = False, width: int = 640, height: int = 480) -> None:
        h5py = _h5()
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"DSEC events file not found: {self.path}")
        self.width, self.height = int(width), int(height)
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as exc:
            raise DsecError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        try:
            for key in ("events/x", "events/y", "events/t", "events/p", "ms_to_idx", "t_offset"):
                if key not in self._f:
                    raise DsecError(f"{self.path}: no /{key} (keys: {sorted(self._f.keys())})")
            self._ev = {k: self._f[f"events/{k}"] for k in "xytp"}
            n = {k: d.shape[0] for k, d in self._ev.items()}
            if len(set(n.values())) != 1:
                raise DsecError(f"{self.path}: /events/* have different lengths {n}")
            self.n_events = n["t"]
            self.t_offset_us = int(self._f["t_offset"][()])
            self.ms_to_idx = np.asarray(self._f["ms_to_idx"], np.int64)
        except BaseException:
            self._f.close()
            raise
        self._rmap = None
        if rectify_map is not None:
            with h5py.File(rectify_map, "r") as g:
                if "rectify_map" not in g:
                    raise DsecError(f"{rectify_map}: no /rectify_map")
                self._rmap = np.asarray(g["rectify_map"], np.float32)
            if self._rmap.shape != (self.height, self.width, 2):
                raise DsecError(f"{rectify_map}: rectify_map is {self._rmap.shape}, expected "
                                f"{(self.height, self.width, 2)}")
        self.rectified = bool(rectified)
        if self.rectified and self._rmap is None:
            raise DsecError(f"{self.path}: rectified=True needs rectify_map")

    def __enter__(self) -> DsecEvents:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the h5 file."""
        self._f.close()

    @property
    def t_first_us(self) -> int:
        """Absolute time of the first event (µs)."""
        return int(self._ev["t"][0]) + self.t_offset_us if self.n_events else self.t_offset_us

    @property
    def t_last_us(self) -> int:
        """Absolute time of the last event (µs)."""
        return int(self._ev["t"][self.n_events - 1]) + self.t_offset_us if self.n_events \
            else self.t_offset_us

    def index_of(self, t_us: int) -> int:
        """Index of the first event at absolute time >= ``t_us`` (through ``ms_to_idx``)."""
        rel = int(t_us) - self.t_offset_us
        if rel <= 0:
            return 0
        ms = rel // 1000
        if ms >= self.ms_to_idx.shape[0]:
            return self.n_events
        lo = int(self.ms_to_idx[ms])
        hi = int(self.ms_to_idx[ms + 1]) if ms + 1 < self.ms_to_idx.shape[0] else self.n_events
        t = np.asarray(self._ev["t"][lo:hi], np.int64)
        return lo + int(np.searchsorted(t, rel, side="left"))

    def _read(self, i0: int, i1: int) -> np.ndarray:
        ev = np.empty(max(i1 - i0, 0), EVENT_DTYPE)
        if ev.shape[0] == 0:
            return ev
        try:
            x = np.asarray(self._ev["x"][i0:i1])
            y = np.asarray(self._ev["y"][i0:i1])
            ev["t"] = (np.asarray(self._ev["t"][i0:i1], np.int64) + self.t_offset_us) * 1000
            ev["polarity"] = np.asarray(self._ev["p"][i0:i1]) > 0
        except OSError as exc:
            raise DsecError(f"{self.path}: cannot read events [{i0}, {i1}) ({exc}); is "
                            "hdf5plugin installed and the file complete?") from None
        ev["x"], ev["y"] = x, y
        if self.rectified:
            ev = self.rectify(ev)
        return ev

    def events_between(self, t0_us: int, t1_us: int) -> np.ndarray:
        """EVENT_DTYPE events with absolute time in [t0_us, t1_us) (t in ns).

        Args:
            t0_us: window start, absolute µs.
            t1_us: window end, absolute µs.

        Returns:
            The events (rectified if the reader was opened with ``rectified=True``).
        """
        return self._read(self.index_of(t0_us), self.index_of(t1_us))

    def rectify(self, ev: np.ndarray) -> np.ndarray:
        """Events moved through the rectification map (rounded; outside the frame dropped)."""
        if self._rmap is None:
            raise DsecError(f"{self.path}: no rectify_map given")
        xy = self._rmap[ev["y"].astype(np.int64), ev["x"].astype(np.int64)]
        xr, yr = np.rint(xy[:, 0]), np.rint(xy[:, 1])
        keep = (xr >= 0) & (xr < self.width) & (yr >= 0) & (yr < self.height)
        out = ev[keep]
        out["x"], out["y"] = xr[keep], yr[keep]
        return out

    def iter_chunks(self, chunk: int = CHUNK_EVENTS):
        """The whole stream in chunks of ``chunk`` events (bounded memory)."""
        for i in range(0, self.n_events, chunk):
            yield self._read(i, min(i + chunk, self.n_events))

    def as_source(self, packet_ns: int = DEFAULT_PACKET_NS, frames: DsecFrames | None = None,
                  no_frames: str | None = None) -> DatasetSource:
        """The recording as a bag-like source (for ``teto track``, ``teto train``).

        Args:
            packet_ns: event time per EventPacket message.
            frames: optional frames on the events' grid (:class:`DsecFrames`; with rectified
                events only).
            no_frames: why there are no frames (named when a frame is asked for).

        Returns:
            A :class:`DatasetSource`.
        """
        return DatasetSource(self.path, self.width, self.height, self.iter_chunks,
                             frames.stream if frames is not None else None,
                             span_ns=(self.t_first_us * 1000, self.t_last_us * 1000),
                             n_images=len(frames) if frames is not None else 0,
                             packet_ns=packet_ns, no_images_reason=no_frames)


# --------------------------------------------------------------------------- frames


def _calib_matrix(calib: dict, path: Path, *keys: str) -> np.ndarray:
    node = calib
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            raise DsecError(f"{path}: no {'/'.join(keys)}")
        node = node[k]
    try:
        return np.asarray(node, np.float64)
    except (TypeError, ValueError):
        raise DsecError(f"{path}: {'/'.join(keys)} is not a number array") from None


def _k(calib: dict, path: Path, cam: str) -> np.ndarray:
    v = _calib_matrix(calib, path, "intrinsics", cam, "camera_matrix")
    if v.shape != (4,):
        raise DsecError(f"{path}: intrinsics/{cam}/camera_matrix must be [fx, fy, cx, cy]")
    return np.array([[v[0], 0.0, v[2]], [0.0, v[1], v[3]], [0.0, 0.0, 1.0]])


def event_frame_homography(calib_path: str | os.PathLike) -> np.ndarray:
    """The 3x3 map from rectified event pixels (camRect0) to rectified frame pixels (camRect1)
    at infinite depth, from DSEC's ``cam_to_cam.yaml``.

    ``T_10`` maps camera-0 points into camera 1 and ``R_rectX`` camera X into camRectX
    (DSEC's naming), so a camRect0 ray ``r`` is ``R_rect1 R_10 R_rect0^T r`` in camRect1.

    Args:
        calib_path: the ``cam_to_cam.yaml`` file.

    Returns:
        ``H`` with ``[u1, v1, w] = H [u0, v0, 1]`` (pixel centres at integers, OpenCV's way).
    """
    from teto_ros.io.yamlfile import read_yaml

    p = Path(calib_path)
    calib = read_yaml(p, "DSEC calibration (calibration/cam_to_cam.yaml)", DsecError)
    r0 = _calib_matrix(calib, p, "extrinsics", "R_rect0")
    r1 = _calib_matrix(calib, p, "extrinsics", "R_rect1")
    t10 = _calib_matrix(calib, p, "extrinsics", "T_10")
    if r0.shape != (3, 3) or r1.shape != (3, 3) or t10.shape != (4, 4):
        raise DsecError(f"{p}: R_rect0 / R_rect1 must be 3x3 and T_10 4x4")
    k0, k1 = _k(calib, p, "camRect0"), _k(calib, p, "camRect1")
    return k1 @ r1 @ t10[:3, :3] @ r0.T @ np.linalg.inv(k0)


class DsecFrames:
    """DSEC's left frames, moved onto the rectified event camera's 640x480 grid.

    Args:
        seq: the sequence folder (``images/left/rectified/``, ``images/timestamps.txt`` and
            ``calibration/cam_to_cam.yaml`` inside).
        width: the event grid's width (DSEC: 640).
        height: the event grid's height (DSEC: 480).
    """

    def __init__(self, seq: str | os.PathLike, width: int = 640, height: int = 480) -> None:
        seq = Path(seq)
        self.images_dir = seq / "images" / "left" / "rectified"
        self.times_path = seq / "images" / "timestamps.txt"
        self.calib_path = seq / "calibration" / "cam_to_cam.yaml"
        paths = frame_list(self.images_dir, DsecError)
        times, _ = read_time_column(self.times_path, DsecError, 1000.0, "image time stamps")
        check_count(paths, times, self.times_path, DsecError)
        hom = event_frame_homography(self.calib_path)
        # frame pixels per event pixel at the grid centre (DSEC: about 2): frames are shrunk
        # by that first (area average), so that the bilinear remap does not alias
        c = np.array([[width / 2, height / 2, 1.0], [width / 2 + 1, height / 2, 1.0],
                      [width / 2, height / 2 + 1, 1.0]]) @ hom.T
        c = c[:, :2] / c[:, 2:]
        (ax, ay), (bx, by) = c[1] - c[0], c[2] - c[0]
        f_ratio = float(np.sqrt(abs(ax * by - ay * bx)))
        probe = cv2.imread(str(paths[0]), cv2.IMREAD_UNCHANGED)
        if probe is None:
            raise DsecError(f"{paths[0]}: not a readable PNG image (missing, truncated or "
                            "corrupted)")
        fh, fw = probe.shape[:2]
        self.frame_size = (int(fw), int(fh))
        prescale = f_ratio if f_ratio > 1.5 else 1.0
        sw = max(1, int(round(fw / prescale))) / fw
        sh = max(1, int(round(fh / prescale))) / fh
        shrink = np.array([[sw, 0.0, 0.5 * sw - 0.5], [0.0, sh, 0.5 * sh - 0.5], [0, 0, 1.0]])
        self.homography = hom
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
        q = np.stack([xx, yy, np.ones_like(xx)], -1) @ (shrink @ hom).T  # (H, W, 3)
        maps = (q[..., 0] / q[..., 2]).astype(np.float32), (q[..., 1] / q[..., 2]).astype(
            np.float32)
        self.width, self.height = int(width), int(height)
        self._frames = FrameFolder(paths, times, DsecError, maps, prescale)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def times_ns(self) -> np.ndarray:
        """Frame times in ns (the file's µs × 1000, the events' clock)."""
        return self._frames.times_ns

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` on the event grid, (480, 640, 3) uint8 RGB (black where unseen)."""
        return self._frames.image(i)

    def stream(self):
        """``(t_ns, rgb)`` of every frame in order."""
        return self._frames.stream()


class DsecFlowSequence:
    """A DSEC training sequence with optical-flow ground truth.

    Args:
        root: the sequence folder (``events/left/`` and ``flow/`` inside), or pass
            ``events_dir`` and ``flow_dir`` when the two downloads are unpacked apart.
        events_dir: the folder with events.h5 and rectify_map.h5.
        flow_dir: the folder with forward/ and forward_timestamps.txt.
    """

    def __init__(self, root: str | os.PathLike | None = None,
                 events_dir: str | os.PathLike | None = None,
                 flow_dir: str | os.PathLike | None = None) -> None:
        ev_dir = Path(events_dir) if events_dir else Path(root) / "events" / "left"
        fl_dir = Path(flow_dir) if flow_dir else Path(root) / "flow"
        self.events = DsecEvents(ev_dir / "events.h5", ev_dir / "rectify_map.h5", rectified=True)
        self.timestamps_us = read_flow_timestamps(fl_dir / "forward_timestamps.txt")[:, :2]
        self._pngs = sorted((fl_dir / "forward").glob("*.png"))
        if len(self._pngs) != self.timestamps_us.shape[0]:
            self.events.close()
            raise DsecError(f"{fl_dir}: {len(self._pngs)} flow PNGs in forward/ but "
                            f"{self.timestamps_us.shape[0]} rows in forward_timestamps.txt")

    def __len__(self) -> int:
        return int(self.timestamps_us.shape[0])

    def __enter__(self) -> DsecFlowSequence:
        return self

    def __exit__(self, *exc) -> None:
        self.events.close()

    def flow(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth forward flow ``i``: ``(flow (H, W, 2), valid (H, W))``."""
        return read_flow_png(self._pngs[i])

    def window_us(self, i: int) -> tuple[int, int]:
        """The (from, to) absolute µs of flow ``i``."""
        a, b = self.timestamps_us[i]
        return int(a), int(b)

    def events_for(self, i: int, before_us: int = 0) -> np.ndarray:
        """Rectified events of flow ``i``'s window, starting ``before_us`` earlier."""
        a, b = self.window_us(i)
        return self.events.events_between(a - before_us, b)


def dsec_frames(seq: str | os.PathLike, rectified: bool) -> tuple[DsecFrames | None, str | None]:
    """The frames a DSEC source streams beside its events, or why there are none.

    Args:
        seq: the sequence folder.
        rectified: whether the events are rectified (frames align with those only).

    Returns:
        ``(DsecFrames or None, reason or None)``; a frame folder that is present but cannot
        be read raises :class:`DsecError`.
    """
    seq = Path(seq)
    if not (seq / "images" / "left" / "rectified").is_dir():
        return None, (f"{seq}: no images/left/rectified/ (DSEC's images_rectified_left "
                      "download, with images/timestamps.txt)")
    if not rectified:
        return None, (f"{seq}: dataset:dsec streams the raw, distorted events; DSEC's frames "
                      "line up with rectified events only: use dataset:dsec_rect:" + str(seq))
    if not (seq / "calibration" / "cam_to_cam.yaml").is_file():
        return None, (f"{seq}: no calibration/cam_to_cam.yaml (DSEC's calibration download): "
                      "it is needed to map the frame camera onto the event camera")
    return DsecFrames(seq), None
