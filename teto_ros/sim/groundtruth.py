"""Exact ground truth of a simulated scene: dense flow, moving-object mask, point tracks.

Times are nanoseconds in the decoded-event time domain (the sensor time of the simulated
events); scene time is ``tau = (t_ns - sensor_t0_ns) * 1e-9`` seconds. Everything is
computed analytically from the scene description (layer shapes + affine motions), so
no textures are needed and any times may be queried.

Visible layer at a point: the topmost layer (last in ``scene.layers``) whose shape contains
it (the background contains everything). Points outside the frame ([-0.5, W-0.5) x
[-0.5, H-0.5)) are not visible.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from teto_ros.io.atomic import atomic_file
from teto_ros.sim.scene import Scene, SceneError, compose_affine, invert_affine

GT_FILENAME = "ground_truth.json"
GT_FORMAT = "teto_ros.sim.ground_truth/1"


class GroundTruthError(ValueError):
    """A ground-truth file or query that is not valid."""


def _apply(m: np.ndarray, x: np.ndarray, y: np.ndarray):
    return m[0, 0] * x + m[0, 1] * y + m[0, 2], m[1, 0] * x + m[1, 1] * y + m[1, 2]


class GroundTruth:
    """Ground truth for ``scene``, with scene time 0 at sensor time ``sensor_t0_ns``."""

    def __init__(
        self,
        scene: Scene,
        sensor_t0_ns: int,
        t_start_ns: int,
        t_end_ns: int,
        frame_times_ns=None,
        sim_config: dict | None = None,
        extra: dict | None = None,
    ):
        self.scene = scene
        self.sensor_t0_ns = int(sensor_t0_ns)
        self.t_start_ns = int(t_start_ns)
        self.t_end_ns = int(t_end_ns)
        if self.t_end_ns < self.t_start_ns:
            raise GroundTruthError(f"ground truth: t_end_ns {t_end_ns} < t_start_ns {t_start_ns}")
        self.frame_times_ns = np.asarray([] if frame_times_ns is None else frame_times_ns,
                                         dtype=np.int64)
        self.sim_config = dict(sim_config or {})
        self.extra = dict(extra or {})

    # -- basics -----------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.scene.width

    @property
    def height(self) -> int:
        return self.scene.height

    @property
    def layer_names(self) -> list[str]:
        return [lay.name for lay in self.scene.layers]

    def tau(self, t_ns) -> float:
        return (int(t_ns) - self.sensor_t0_ns) * 1e-9

    def layer_matrix(self, i: int, t_ns) -> np.ndarray:
        """2x3 map reference -> image of layer ``i`` at ``t_ns``."""
        return self.scene.layers[i].motion.matrix(self.tau(t_ns))

    def _top_layer(self, x: np.ndarray, y: np.ndarray, tau: float,
                   above: np.ndarray | None = None) -> np.ndarray:
        """Index of the topmost layer covering (x, y) at tau; if ``above`` is given, only layers
        with index > above count (others give -1 where nothing above covers)."""
        idx = np.zeros(x.shape, np.int64) if above is None else np.full(x.shape, -1, np.int64)
        for i in range(1, len(self.scene.layers)):
            lay = self.scene.layers[i]
            px, py = _apply(invert_affine(lay.motion.matrix(tau)), x, y)
            inside = lay.inside_ref(px, py)
            if above is not None:
                inside &= i > above
            idx[inside] = i
        return idx

    def layer_map(self, t_ns) -> np.ndarray:
        """(H, W) int64: index into ``scene.layers`` of the
        layer visible at each pixel at ``t_ns``."""
        yy, xx = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return self._top_layer(xx, yy, self.tau(t_ns))

    def moving_mask(self, t_ns) -> np.ndarray:
        """(H, W) bool: pixels showing an independently moving object at ``t_ns``."""
        lm = self.layer_map(t_ns)
        indep = np.array([lay.independent for lay in self.scene.layers], bool)
        return indep[lm]

    def flow(self, t0_ns, t1_ns) -> np.ndarray:
        """(H, W, 2) float32 forward flow: where the point seen
        at each pixel at t0 is at t1 (dx, dy)."""
        tau0, tau1 = self.tau(t0_ns), self.tau(t1_ns)
        yy, xx = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        lm = self._top_layer(xx, yy, tau0)
        out = np.zeros((self.height, self.width, 2), np.float32)
        for i, lay in enumerate(self.scene.layers):
            sel = lm == i
            if not sel.any():
                continue
            m = compose_affine(lay.motion.matrix(tau1), invert_affine(lay.motion.matrix(tau0)))
            x1, y1 = _apply(m, xx[sel], yy[sel])
            out[sel, 0] = x1 - xx[sel]
            out[sel, 1] = y1 - yy[sel]
        return out

    def tracks(self, xy0, t0_ns, times_ns):
        """Point tracks of queries ``xy0`` (Q, 2) seen at ``t0_ns``, at ``times_ns`` (T,).

        Returns ``(xy (Q, T, 2) float32, visible (Q, T) bool)``. Each query follows the layer
        visible at it at t0; it is not visible at t when a layer above covers it or it is
        outside the frame.
        """
        xy0 = np.asarray(xy0, dtype=np.float64)
        if xy0.ndim != 2 or xy0.shape[1] != 2:
            raise GroundTruthError(f"tracks: xy0 must have shape (Q, 2), got {xy0.shape}")
        times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        q, nt = xy0.shape[0], times.shape[0]
        xy = np.zeros((q, nt, 2), np.float32)
        vis = np.zeros((q, nt), bool)
        if q == 0 or nt == 0:
            return xy, vis
        tau0 = self.tau(t0_ns)
        x0, y0 = xy0[:, 0], xy0[:, 1]
        lay_idx = self._top_layer(x0, y0, tau0)
        refx = np.empty(q)
        refy = np.empty(q)
        for i, lay in enumerate(self.scene.layers):
            sel = lay_idx == i
            if sel.any():
                refx[sel], refy[sel] = _apply(invert_affine(lay.motion.matrix(tau0)), x0[sel],
                                              y0[sel])
        for j, t in enumerate(times):
            tau = self.tau(t)
            px = np.empty(q)
            py = np.empty(q)
            for i, lay in enumerate(self.scene.layers):
                sel = lay_idx == i
                if sel.any():
                    px[sel], py[sel] = _apply(lay.motion.matrix(tau), refx[sel], refy[sel])
            covered = self._top_layer(px, py, tau, above=lay_idx) >= 0
            inframe = ((px >= -0.5) & (px < self.width - 0.5)
                       & (py >= -0.5) & (py < self.height - 0.5))
            xy[:, j, 0] = px
            xy[:, j, 1] = py
            vis[:, j] = inframe & ~covered
        return xy, vis

    def tracks_queries(self, queries, times_ns):
        """Tracks of queries with their own query times: ``queries`` (Q, 3) rows
        ``(t_query_ns, x, y)``; returns ``(xy (Q, T, 2) float32, visible (Q, T) bool)`` at
        ``times_ns``. Each query follows the layer visible at it at its own query time."""
        qa = np.asarray(queries, dtype=np.float64)
        if qa.ndim != 2 or qa.shape[1] != 3:
            raise GroundTruthError("tracks_queries: queries must have shape (Q, 3) [t_ns, x, y], "
                                   f"got {qa.shape}")
        tq = np.asarray(queries)[:, 0].astype(np.int64) if qa.shape[0] else np.zeros(0, np.int64)
        times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        xy = np.zeros((qa.shape[0], times.shape[0], 2), np.float32)
        vis = np.zeros((qa.shape[0], times.shape[0]), bool)
        for t in np.unique(tq):
            sel = tq == t
            xy[sel], vis[sel] = self.tracks(qa[sel, 1:3], int(t), times)
        return xy, vis

    # -- persistence ------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "format": GT_FORMAT,
            "time_domain": "decoded sensor time, ns; scene time tau = (t_ns - sensor_t0_ns) * "
                           "1e-9 s",
            "sensor_t0_ns": self.sensor_t0_ns,
            "t_start_ns": self.t_start_ns,
            "t_end_ns": self.t_end_ns,
            "width": self.width,
            "height": self.height,
            "frame_times_ns": [int(v) for v in self.frame_times_ns],
            "sim_config": self.sim_config,
            "extra": self.extra,
            "scene": self.scene.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "ground truth") -> "GroundTruth":
        if not isinstance(d, dict) or d.get("format") != GT_FORMAT:
            raise GroundTruthError(f"{where}: not a {GT_FORMAT} document")
        for k in ("sensor_t0_ns", "t_start_ns", "t_end_ns", "scene"):
            if k not in d:
                raise GroundTruthError(f"{where}: missing field {k!r}")
        try:
            scene = Scene.from_dict(d["scene"])
        except SceneError as exc:
            raise GroundTruthError(f"{where}: {exc}") from None
        return cls(
            scene,
            d["sensor_t0_ns"],
            d["t_start_ns"],
            d["t_end_ns"],
            frame_times_ns=d.get("frame_times_ns"),
            sim_config=d.get("sim_config"),
            extra=d.get("extra"),
        )

    def save(self, path) -> Path:
        """Write JSON atomically to ``path`` (a file, or a
        directory -> ``DIR/ground_truth.json``)."""
        path = Path(path)
        if path.is_dir():
            path = path / GT_FILENAME
        with atomic_file(path, "w") as f:
            json.dump(self.to_dict(), f, indent=1)
        return path


def load_ground_truth(bag_dir) -> GroundTruth:
    """Load the ground truth stored next to a simulated bag (``BAG/ground_truth.json``),
    or from the JSON file itself."""
    p = Path(bag_dir)
    f = p / GT_FILENAME if p.is_dir() else p
    if not f.exists():
        raise FileNotFoundError(f"no ground truth at {f} (bags made by `teto simulate` have "
                                f"{GT_FILENAME})")
    try:
        d = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise GroundTruthError(f"{f}: not valid JSON ({exc})") from None
    return GroundTruth.from_dict(d, where=str(f))
