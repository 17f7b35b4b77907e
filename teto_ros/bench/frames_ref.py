"""The ``frames`` teacher as an online tracker on RGB frames: the weight-free RGB reference of
``teto bench track`` (``--backend frames`` / ``--compare frames``).

It is not a registered motion backend: the event pipeline and the nodes have no RGB frames.
The bench renders the simulated scene's RGB frames at the output times and calls
:meth:`FramesTracker.step_rgb` instead of ``step``.
"""

from __future__ import annotations

import numpy as np

from teto_ros.motion.base import Estimator, MotionInputError, MotionOutput, Timer
from teto_ros.train.teachers import FramesTeacher

__all__ = ["FramesTracker"]


class FramesTracker(Estimator):
    """The ``frames`` teacher as an online tracker on RGB frames: a reference for
    ``teto bench track`` (``--backend frames`` / ``--compare frames``), not a motion backend
    (the event pipeline has no RGB frames, so it is not registered).

    Per output frame (:meth:`step_rgb`): the step flow is DIS from the previous frame
    (:meth:`FramesTeacher.flow_pair`); ``flow_ref`` chains every anchor-frame (first frame)
    pixel and each query is chained from its query frame with :meth:`FramesTeacher.chain_step`,
    so a query stays visible while every step passes the forward-backward, inside and
    photometric checks, exactly as the teacher's tracks; its confidence is the teacher's.

    Args:
        preset: DIS preset of the teacher.
        queries: a QueryManager (else one from ``query_cfg``).
        **query_cfg: QueryManager options.
    """

    name = "frames"
    needs_rgb = True

    def __init__(self, preset: str = "medium", queries=None, **query_cfg):
        super().__init__(queries, **query_cfg)
        self.teacher = FramesTeacher(preset=preset)

    def reset(self, width: int, height: int) -> None:
        """Start a stream of the given geometry (no frame yet)."""
        super().reset(width, height)
        self._prev = None  # (grey u8, blur f32) of the previous frame
        self.t_ref_ns: int | None = None
        self._q = {"ids": np.zeros(0, np.uint32), "ref": np.zeros(0, np.float32),
                   "alive": np.zeros(0, bool), "err": np.zeros(0, np.float32)}

    def step(self, stack, t_ns: int, events=None, stack_spec=None):
        """Refused: this reference reads RGB frames (:meth:`step_rgb`)."""
        raise MotionInputError("frames: a reference on RGB frames; call step_rgb(rgb, t_ns)")

    def _query_state(self, q, blur) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-query ``(known, ref, alive, err)`` aligned with ``q.ids``. A query new since
        the last frame takes its reference appearance where it was put: in the previous
        frame when it was added for an earlier time (it moves with this step), else here."""
        n, old = len(q), self._q
        src = self._prev[1] if self._prev is not None else blur
        px, py = q.xy[:, 0], q.xy[:, 1]
        ref = np.where(q.t_query_ns < self._t_now, FramesTeacher.sample(src, px, py),
                       FramesTeacher.sample(blur, px, py)).astype(np.float32)
        known, alive, err = np.zeros(n, bool), np.ones(n, bool), np.zeros(n, np.float32)
        if len(old["ids"]):
            pos = np.minimum(np.searchsorted(old["ids"], q.ids), len(old["ids"]) - 1)
            known = old["ids"][pos] == q.ids
            ref[known] = old["ref"][pos[known]]
            alive[known] = old["alive"][pos[known]]
            err[known] = old["err"][pos[known]]
        return known, ref, alive, err

    def step_rgb(self, rgb: np.ndarray, t_ns: int):
        """The output at ``t_ns`` from the ``(H, W, 3)`` uint8 RGB frame of that time.

        Returns:
            The :class:`~teto_ros.motion.base.MotionOutput` at ``t_ns``.

        Raises:
            MotionInputError: a frame of another geometry or dtype.
        """
        self._require_reset()
        rgb = np.asarray(rgb)
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise MotionInputError(
                f"frames.step_rgb: need a ({self.height}, {self.width}, 3) uint8 frame, got "
                f"{rgb.shape} {rgb.dtype}")
        timer = Timer()
        grey, blur = FramesTeacher.prepare(rgb)
        q = self.queries
        s2 = 2.0 * self.teacher.config["conf_sigma"] ** 2
        h, w = self.height, self.width
        if self._prev is None:  # the anchor frame
            self.t_ref_ns = int(t_ns)
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            self._grid = (xx, yy)
            self._dense = (xx.copy(), yy.copy())
            self._anchor_blur = blur
            flow = np.zeros((h, w, 2), np.float32)
        else:
            fw = self.teacher.flow_pair(self._prev[0], grey)
            bw = self.teacher.flow_pair(grey, self._prev[0])
            flow = fw
            nx, ny, *_ = self.teacher.chain_step(fw, bw, *self._dense, blur, self._anchor_blur)
            self._dense = (nx, ny)
        self._t_now = int(t_ns)
        if len(q):
            known, ref, alive, err = self._query_state(q, blur)
            # queries added for an earlier time move with this step; those added now stay
            move = known | (q.t_query_ns < int(t_ns))
            xy = q.xy.copy()
            conf = np.ones(len(q), np.float32)
            if self._prev is not None and move.any():
                px, py = q.xy[move, 0], q.xy[move, 1]
                nx, ny, e, ok, photo = self.teacher.chain_step(fw, bw, px, py, blur, ref[move])
                xy[move, 0], xy[move, 1] = nx, ny
                alive[move] &= ok
                err[move] += e
                conf[move] = np.exp(-err[move] / s2) * photo
            conf = np.where(alive, conf, 0.0).astype(np.float32)
            ids = q.ids.copy()  # increasing; update may drop seeded queries (realigned later)
            q.update(xy, alive, conf)
            self._q = {"ids": ids, "ref": ref, "alive": alive, "err": err}
        q.reseed(t_ns=t_ns)
        self._prev = (grey, blur)
        xx, yy = self._grid
        flow_ref = np.stack([self._dense[0] - xx, self._dense[1] - yy], -1).astype(np.float32)
        return MotionOutput(t_ns=int(t_ns), flow=np.ascontiguousarray(flow, np.float32),
                            flow_ref=flow_ref, t_ref_ns=int(self.t_ref_ns),
                            tracks=q.trackset(), timing=timer.finish())
