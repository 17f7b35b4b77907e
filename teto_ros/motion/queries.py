"""Query (track) management: user queries, run-time add/remove, automatic re-seeding.

A :class:`QueryManager` holds the current query set of one estimator. Two kinds of
queries exist:

- **user** queries (``add(xy, user=True)``, what ``Estimator.add_queries`` makes): kept
  until removed; when they leave the image or lose confidence they are reported
  ``visible=False`` but keep their id.
- **seeded** queries (made by :meth:`reseed`): die when they leave the image or their
  confidence stays below ``min_confidence`` for ``patience`` consecutive updates; dead
  seeds are dropped and :meth:`reseed` places new ones (up to ``max_queries`` in total)
  where no live track is within ``min_distance`` pixels, on a regular grid
  (``seeding="grid"``) or at Shi-Tomasi corners of an image (``seeding="corners"``,
  falling back to the grid where there is no image). ``seeding="none"`` never seeds.

Everything is vectorised over queries (no Python loops over points).
"""

from __future__ import annotations

import numpy as np

__all__ = ["QueryError", "QueryManager"]


class QueryError(ValueError):
    """Bad query input (shape, non-finite coordinates, bad configuration)."""


_SEEDINGS = ("grid", "corners", "none")


class QueryManager:
    """The query set of one estimator (module docstring: user and seeded queries).

    Args:
        max_queries: at most this many queries in all (seeding fills up to it).
        seeding: ``"grid"``, ``"corners"`` or ``"none"``.
        min_distance: minimum distance between seeds and live tracks in px (None: from
            ``max_queries`` and the image size).
        min_confidence: a seeded query whose confidence stays below this dies.
        patience: consecutive low-confidence updates after which a seeded query dies.
        border: seeds keep this many pixels from the image border.
        reseed_every: re-seed every this many updates.

    Raises:
        QueryError: an unknown seeding, or ``max_queries`` < 0 or ``patience`` < 1.
    """
    def __init__(
        self,
        max_queries: int = 256,
        seeding: str = "grid",
        min_distance: float | None = None,
        min_confidence: float = 0.3,
        patience: int = 3,
        border: int = 4,
        reseed_every: int = 1,
    ) -> None:
        if seeding not in _SEEDINGS:
            raise QueryError(f"QueryManager: seeding must be one of {_SEEDINGS}, got {seeding!r}")
        if int(max_queries) < 0:
            raise QueryError(f"QueryManager: max_queries must be >= 0, got {max_queries}")
        if int(patience) < 1:
            raise QueryError(f"QueryManager: patience must be >= 1, got {patience}")
        self.max_queries = int(max_queries)
        self.seeding = seeding
        self.min_distance = None if min_distance is None else float(min_distance)
        self.min_confidence = float(min_confidence)
        self.patience = int(patience)
        self.border = int(border)
        self.reseed_every = max(1, int(reseed_every))
        self.width: int | None = None
        self.height: int | None = None
        self._next_id = 0
        self._updates = 0
        self._clear()

    # ------------------------------------------------------------------ state
    def _clear(self) -> None:
        self.ids = np.zeros(0, np.uint32)
        self.xy = np.zeros((0, 2), np.float32)
        self.visible = np.zeros(0, bool)
        self.confidence = np.zeros(0, np.float32)
        self.age = np.zeros(0, np.uint32)
        self.user = np.zeros(0, bool)
        self.t_query_ns = np.zeros(0, np.int64)
        self._low = np.zeros(0, np.int32)  # consecutive low-confidence updates

    def reset(self, width: int, height: int) -> None:
        """Forget every query (ids keep increasing so they are never reused)."""
        self.width, self.height = int(width), int(height)
        self._updates = 0
        self._clear()

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def spacing(self) -> float:
        """Grid spacing / minimum distance between seeds, in pixels."""
        if self.min_distance is not None:
            return self.min_distance
        if self.width is None or self.max_queries == 0:
            return 16.0
        return float(max(4.0, np.sqrt(self.width * self.height / max(self.max_queries, 1))))

    def _append(self, xy: np.ndarray, t_ns: int | None, user: bool) -> np.ndarray:
        n = xy.shape[0]
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.uint32)
        self._next_id += n
        inside = self._inside(xy)
        self.ids = np.concatenate([self.ids, ids])
        self.xy = np.concatenate([self.xy, xy.astype(np.float32)])
        self.visible = np.concatenate([self.visible, inside])
        self.confidence = np.concatenate([self.confidence, inside.astype(np.float32)])
        self.age = np.concatenate([self.age, np.zeros(n, np.uint32)])
        self.user = np.concatenate([self.user, np.full(n, user)])
        self.t_query_ns = np.concatenate([self.t_query_ns,
                                          np.full(n, -1 if t_ns is None else int(t_ns), np.int64)])
        self._low = np.concatenate([self._low, np.zeros(n, np.int32)])
        return ids

    def _inside(self, xy: np.ndarray) -> np.ndarray:
        if self.width is None:
            return np.ones(xy.shape[0], bool)
        return ((xy[:, 0] >= 0) & (xy[:, 1] >= 0)
                & (xy[:, 0] <= self.width - 1) & (xy[:, 1] <= self.height - 1))

    def _keep(self, keep: np.ndarray) -> None:
        for name in ("ids", "xy", "visible", "confidence", "age", "user", "t_query_ns", "_low"):
            setattr(self, name, getattr(self, name)[keep])

    # ------------------------------------------------------------------ user API
    def add(self, xy, t_ns: int | None = None, user: bool = True) -> np.ndarray:
        """Add queries at pixel positions ``xy`` (N, 2) (x, y); returns their ids."""
        arr = np.asarray(xy, dtype=np.float64)
        if arr.size == 0:
            return np.zeros(0, np.uint32)
        if arr.ndim == 1 and arr.shape[0] == 2:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise QueryError(
                f"add_queries: expected (N, 2) x,y coordinates, got shape {arr.shape}")
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise QueryError(f"add_queries: query {int(np.flatnonzero(bad)[0])} has non-finite "
                             "coordinates")
        if self.width is not None:
            out = ~self._inside(arr)
            if out.any():
                k = int(np.flatnonzero(out)[0])
                raise QueryError(
                    f"add_queries: query {k} at ({arr[k, 0]:.1f}, {arr[k, 1]:.1f}) is outside the "
                    f"{self.width}x{self.height} image"
                )
        return self._append(arr.astype(np.float32), t_ns, user)

    def remove(self, ids) -> int:
        """Remove queries by id; unknown ids are ignored. Returns the number removed."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.size == 0 or len(self) == 0:
            return 0
        drop = np.isin(self.ids.astype(np.int64), ids)
        self._keep(~drop)
        return int(drop.sum())

    def clear(self) -> None:
        self._clear()

    # ------------------------------------------------------------------ estimator API
    def update(self, xy, visible=None, confidence=None, held=None) -> np.ndarray:
        """Store propagated positions (N, 2) for the current queries (same order as ``ids``).

        ``visible``/``confidence`` default to "inside the image" / 1. Queries leaving the
        image become invisible. ``held`` (N,) bool marks queries the estimator reports
        occluded but still follows (moved by their own motion under an occluder): they do
        not count towards a seeded query's death while inside the image. Returns the ids of
        the seeded queries that died (removed).
        """
        n = len(self)
        xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
        if xy.shape[0] != n:
            raise QueryError(f"QueryManager.update: got {xy.shape[0]} positions for {n} queries")
        conf = (np.ones(n, np.float32) if confidence is None
                else np.asarray(confidence, np.float32).reshape(n))
        vis = np.ones(n, bool) if visible is None else np.asarray(visible, bool).reshape(n)
        finite = np.isfinite(xy).all(axis=1)
        xy = np.where(finite[:, None], xy, self.xy)
        inside = self._inside(xy) & finite
        vis = vis & inside
        conf = np.where(inside, np.clip(np.nan_to_num(conf), 0.0, 1.0), 0.0).astype(np.float32)
        self.xy, self.visible, self.confidence = xy, vis, conf
        self.age = self.age + np.uint32(1)
        self._updates += 1
        low = (conf < self.min_confidence) | ~vis
        if held is not None:
            low &= ~np.asarray(held, bool).reshape(n)
        self._low = np.where(low, self._low + 1, 0).astype(np.int32)
        dead = ~self.user & (~inside | (self._low >= self.patience))
        dead_ids = self.ids[dead]
        if dead.any():
            self._keep(~dead)
        return dead_ids

    def _candidates_grid(self) -> np.ndarray:
        s = self.spacing
        b = self.border
        xs = np.arange(b + s / 2, self.width - b, s, dtype=np.float32)
        ys = np.arange(b + s / 2, self.height - b, s, dtype=np.float32)
        if xs.size == 0 or ys.size == 0:
            return np.zeros((0, 2), np.float32)
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def _candidates_corners(self, image: np.ndarray, budget: int) -> np.ndarray:
        import cv2

        img = np.abs(np.asarray(image, dtype=np.float32))
        if img.ndim == 3:
            img = img.sum(axis=2)
        peak = float(img.max()) if img.size else 0.0
        if peak <= 0:
            return np.zeros((0, 2), np.float32)
        img8 = np.clip(img * (255.0 / peak), 0, 255).astype(np.uint8)
        mask = np.zeros(img8.shape, np.uint8)
        b = self.border
        mask[b : img8.shape[0] - b, b : img8.shape[1] - b] = 255
        pts = cv2.goodFeaturesToTrack(
            img8, maxCorners=int(max(budget * 4, 16)), qualityLevel=0.01,
            minDistance=self.spacing, mask=mask
        )
        if pts is None:
            return np.zeros((0, 2), np.float32)
        return pts.reshape(-1, 2).astype(np.float32)

    def reseed(self, image: np.ndarray | None = None, t_ns: int | None = None,
               force: bool = False) -> np.ndarray:
        """Add seeded queries where no live track is near, up to ``max_queries``. Returns new ids.

        Runs every ``reseed_every`` updates (or when ``force``). ``image`` is used by the
        corner seeding (any (H, W) or (H, W, B) array whose magnitude shows structure).
        """
        if self.seeding == "none" or self.width is None:
            return np.zeros(0, np.uint32)
        if not force and len(self) > 0 and self._updates % self.reseed_every != 0:
            return np.zeros(0, np.uint32)
        budget = self.max_queries - len(self)
        if budget <= 0:
            return np.zeros(0, np.uint32)
        if self.seeding == "corners" and image is not None:
            cand = self._candidates_corners(image, budget)
        else:
            cand = self._candidates_grid()
        if cand.shape[0] == 0:
            return np.zeros(0, np.uint32)
        live = self.xy[self.visible] if len(self) else np.zeros((0, 2), np.float32)
        if live.shape[0]:
            from scipy.spatial import cKDTree

            d, _ = cKDTree(live).query(cand, k=1)
            cand = cand[d >= self.spacing * 0.75]
        if cand.shape[0] > budget:
            if self.seeding == "grid":
                # spread the budget evenly over the free candidates
                idx = np.round(np.linspace(0, cand.shape[0] - 1, budget)).astype(np.int64)
                cand = cand[np.unique(idx)]
            else:  # corners come sorted by strength
                cand = cand[:budget]
        return self._append(cand, t_ns, user=False)

    def trackset(self):
        """The current queries as a :class:`teto_ros.motion.base.TrackSet`."""
        from teto_ros.motion.base import TrackSet

        return TrackSet(self.ids.copy(), self.xy.copy(), self.visible.copy(),
                        self.confidence.copy(), self.age.copy())
