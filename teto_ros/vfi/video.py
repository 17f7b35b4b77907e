"""H.264 MP4 output of interpolated sequences (PyAV's libx264), written atomically.

Each frame carries its own presentation time (microseconds from the first frame's stamp),
so the file plays at the new rate even where the input's frame spacing varies; the stream's
nominal rate is ``fps``. ``side_by_side=True`` puts the input (the latest input frame,
repeated) left of the output, with labels, for looking.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from teto_ros.io.atomic import PendingFile
from teto_ros.vfi.base import VfiError

__all__ = ["H264Writer", "to_rgb"]


def to_rgb(image: np.ndarray, encoding: str) -> np.ndarray:
    """An (H, W, 3) RGB view of a frame in ``encoding`` (rgb8, bgr8, mono8).

    Args:
        image: the frame.
        encoding: its ROS image encoding.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    if encoding == "rgb8":
        return image
    if encoding == "bgr8":
        return image[:, :, ::-1]
    if encoding == "mono8":
        return np.repeat(image[:, :, None], 3, axis=2)
    raise VfiError(f"video: unsupported image encoding {encoding!r} (rgb8, bgr8, mono8)")


class H264Writer(PendingFile):
    """Frames -> H.264 MP4 (yuv420p, libx264 ``crf``), atomically on :meth:`close`.

    Args:
        path: the .mp4 to write.
        fps: nominal frame rate.
        side_by_side: also show the input frame left of each output frame.
        crf: x264 constant rate factor (lower: better, larger).
    """

    def __init__(self, path, fps: float, side_by_side: bool = False, crf: int = 18) -> None:
        try:
            import av  # noqa: F401  (PyAV, pinned in requirements.txt)
        except ImportError as exc:  # pragma: no cover - av is a pinned dependency
            raise VfiError(
                f"video {path}: H.264 output needs PyAV (pip install av): {exc}"
            ) from None
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise VfiError(f"video {self.path}: directory {self.path.parent} does not exist")
        if not fps > 0:
            raise VfiError(f"video {self.path}: frame rate must be > 0, got {fps}")
        self.fps = float(fps)
        self.side_by_side = bool(side_by_side)
        self.crf = int(crf)
        super().__init__(self.path, ".mp4")
        self._container = None
        self._stream = None
        self._t0: int | None = None
        self._last_pts = -1
        self.frames = 0

    def _open(self, w: int, h: int) -> None:
        import av

        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        rate = Fraction(self.fps).limit_denominator(1001)
        s = self._container.add_stream("libx264", rate=rate)
        s.width, s.height = w, h
        s.pix_fmt = "yuv420p"
        s.options = {"crf": str(self.crf), "preset": "veryfast"}
        s.codec_context.time_base = Fraction(1, 1_000_000)
        self._stream = s

    def add(self, rgb: np.ndarray, stamp_ns: int, input_rgb: np.ndarray | None = None) -> None:
        """Append one frame.

        Args:
            rgb: (H, W, 3) uint8 RGB output frame.
            stamp_ns: its stamp (ns); presentation time = stamp - first stamp.
            input_rgb: the input frame shown beside it (``side_by_side``).
        """
        import av
        import cv2

        frame = rgb
        if self.side_by_side:
            left = np.array(input_rgb if input_rgb is not None else np.zeros_like(rgb))  # copies
            right = np.array(rgb)
            for img, label in ((left, "input"), (right, "interpolated")):
                cv2.putText(
                    img,
                    label,
                    (8, 22),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.6,
                    (255, 255, 255),
                    2,
                    cv2.LINE_AA,
                )
            frame = np.hstack([left, right])
        frame = np.ascontiguousarray(frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2])
        if self._container is None:
            self._open(frame.shape[1], frame.shape[0])
        if self._t0 is None:
            self._t0 = int(stamp_ns)
        pts = max((int(stamp_ns) - self._t0) // 1000, self._last_pts + 1)
        self._last_pts = pts
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        vf.pts = pts
        vf.time_base = Fraction(1, 1_000_000)
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def _opened(self) -> bool:
        return self._container is not None

    def _finish(self) -> None:
        for packet in self._stream.encode():  # flush the encoder
            self._container.mux(packet)
        self._container.close()

    def _release(self) -> None:
        try:
            self._container.close()
        except Exception:  # pragma: no cover - best effort: the file is dropped anyway
            pass
