"""Training samples from a corpus of paired event + RGB recordings (paper appendix, "Event
representation" and "Training").

A *corpus* is a folder with ``manifest.json`` (format :data:`CORPUS_FORMAT`) listing scene
folders. Each scene folder holds a *scene cache* (written by ``teto simulate --corpus`` or
:func:`teto_ros.train.corpus.import_bag`), so that samples load without decoding a bag:

- ``events.npy``: the decoded events (``EVENT_DTYPE``, sorted by ``t``), memory-mapped;
- ``frames.npy``: ``(F, Hr, Wr, 3)`` uint8 RGB frames, memory-mapped;
- ``frame_times_ns.npy``: ``(F,)`` int64 frame times in the event time domain;
- ``scene_cache.json``: sizes, the event -> RGB :class:`SensorMap`, the source;
- for simulated scenes also the bag itself and ``ground_truth.json`` (evaluation only).

A :class:`Sample` is ``T`` frames at RGB timestamps ``start + stride * k`` with the event
stacks (``teto_ros.events.stack``, the ``N`` most recent events before each frame time, ``B``
bins) at the same timestamps. The crop is chosen in event pixels and mapped to RGB pixels by
the scene's :class:`SensorMap` (identity for a shared sensor); the RGB crop is resampled onto
the event crop's pixel grid, so every tensor of a sample shares one grid.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from teto_ros.events.stack import ExpStacker
from teto_ros.events.types import EVENT_DTYPE
from teto_ros.io.atomic import atomic_file

CORPUS_FORMAT = "teto_ros.train.corpus/1"
CACHE_FORMAT = "teto_ros.train.scene_cache/1"
MANIFEST = "manifest.json"
CACHE_INFO = "scene_cache.json"
EVENTS_FILE = "events.npy"
FRAMES_FILE = "frames.npy"
TIMES_FILE = "frame_times_ns.npy"
# the aspect ratios of the event and RGB images may differ by this much (relative) before a
# scene needs an explicit sensor map (a beamsplitter rig with both sensors seeing one field)
ASPECT_TOLERANCE = 0.01


class DataError(ValueError):
    """A corpus, scene cache or sample request that does not fit (names the file or key)."""


@dataclass(frozen=True)
class SensorMap:
    """Affine map from event pixel centres to RGB pixel coordinates (no rotation):
    ``x_rgb = sx * x_ev + ox``, ``y_rgb = sy * y_ev + oy``.

    For one shared sensor it is the identity; for two aligned sensors seeing one field of view
    it is :meth:`from_sizes` (the appendix's "resolution difference between event and RGB
    sensors").
    """

    sx: float = 1.0
    sy: float = 1.0
    ox: float = 0.0
    oy: float = 0.0

    @classmethod
    def from_sizes(cls, event_wh, rgb_wh, where: str = "scene") -> "SensorMap":
        """The map between two sensors that see the same field of view.

        Args:
            event_wh: ``(width, height)`` of the event sensor.
            rgb_wh: ``(width, height)`` of the RGB images.
            where: named in the error message.

        Returns:
            The identity for equal sizes, else the pixel-centre preserving scaling.

        Raises:
            DataError: when the aspect ratios differ (then the rig needs an explicit map).
        """
        ew, eh = (int(v) for v in event_wh)
        rw, rh = (int(v) for v in rgb_wh)
        if (ew, eh) == (rw, rh):
            return cls()
        sx, sy = rw / ew, rh / eh
        if abs(sx / sy - 1.0) > ASPECT_TOLERANCE:
            raise DataError(
                f"{where}: event sensor {ew}x{eh} and RGB images {rw}x{rh} have different aspect "
                f"ratios; give an explicit sensor_map {{sx, sy, ox, oy}} for this rig"
            )
        return cls(sx, sy, 0.5 * sx - 0.5, 0.5 * sy - 0.5)

    @classmethod
    def from_dict(cls, d, where: str = "sensor_map") -> "SensorMap":
        """Read ``{"sx", "sy", "ox", "oy"}`` (all numbers, sx and sy > 0)."""
        if not isinstance(d, dict) or set(d) != {"sx", "sy", "ox", "oy"}:
            raise DataError(f"{where}: expected keys sx, sy, ox, oy, got {d!r}")
        try:
            m = cls(*(float(d[k]) for k in ("sx", "sy", "ox", "oy")))
        except (TypeError, ValueError):
            raise DataError(f"{where}: values must be numbers, got {d!r}") from None
        if not (m.sx > 0 and m.sy > 0 and all(math.isfinite(v) for v in (m.ox, m.oy))):
            raise DataError(f"{where}: sx, sy must be > 0 and offsets finite, got {d!r}")
        return m

    def to_dict(self) -> dict:
        """JSON form (see :meth:`from_dict`)."""
        return {"sx": self.sx, "sy": self.sy, "ox": self.ox, "oy": self.oy}

    @property
    def is_identity(self) -> bool:
        """True for one shared sensor."""
        return (self.sx, self.sy, self.ox, self.oy) == (1.0, 1.0, 0.0, 0.0)

    def crop_to_rgb(self, crop) -> tuple[float, float, float, float]:
        """Event crop ``(x0, y0, w, h)`` -> RGB box ``(x0, y0, w, h)`` (floats, pixel edges)."""
        x0, y0, w, h = crop
        return (
            self.sx * (x0 - 0.5) + self.ox + 0.5,
            self.sy * (y0 - 0.5) + self.oy + 0.5,
            self.sx * w,
            self.sy * h,
        )


def write_scene_cache(
    scene_dir,
    events: np.ndarray,
    frames: np.ndarray,
    frame_times_ns: np.ndarray,
    event_size,
    *,
    sensor_map: SensorMap | None = None,
    source: dict | None = None,
) -> Path:
    """Write the cache files of one scene (each atomically; ``scene_cache.json`` last).

    Args:
        scene_dir: the scene folder (created if missing; a simulated bag's folder).
        events: ``EVENT_DTYPE`` events sorted by ``t``.
        frames: ``(F, Hr, Wr, 3)`` uint8 RGB frames.
        frame_times_ns: ``(F,)`` increasing frame times in the events' time domain.
        event_size: ``(width, height)`` of the event sensor.
        sensor_map: event -> RGB pixel map; default :meth:`SensorMap.from_sizes`.
        source: JSON-able provenance (bag path, topics, simulator parameters).

    Returns:
        The path of ``scene_cache.json``.
    """
    scene_dir = Path(scene_dir)
    ew, eh = (int(v) for v in event_size)
    events = np.ascontiguousarray(events)
    frames = np.ascontiguousarray(frames)
    times = np.ascontiguousarray(frame_times_ns, dtype=np.int64)
    if events.dtype != EVENT_DTYPE:
        raise DataError(f"{scene_dir}: events must have EVENT_DTYPE, got {events.dtype}")
    if events.size == 0:
        raise DataError(f"{scene_dir}: no events (an event + RGB scene needs events)")
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
        raise DataError(
            f"{scene_dir}: frames must be (F, H, W, 3) uint8, got {frames.dtype} {frames.shape}"
        )
    if frames.shape[0] < 2 or times.shape != (frames.shape[0],):
        raise DataError(
            f"{scene_dir}: need >= 2 frames with one time each, got {frames.shape[0]} frames, "
            f"{times.shape[0]} times"
        )
    if np.any(np.diff(times) <= 0):
        raise DataError(f"{scene_dir}: frame times are not strictly increasing")
    if np.any(np.diff(events["t"]) < 0):
        raise DataError(f"{scene_dir}: events are not sorted by time")
    if int(events["x"].max()) >= ew or int(events["y"].max()) >= eh:
        raise DataError(f"{scene_dir}: events lie outside the {ew}x{eh} event sensor")
    rh, rw = frames.shape[1:3]
    smap = sensor_map or SensorMap.from_sizes((ew, eh), (rw, rh), where=str(scene_dir))
    for name, arr in ((EVENTS_FILE, events), (FRAMES_FILE, frames), (TIMES_FILE, times)):
        with atomic_file(scene_dir / name) as f:
            np.save(f, arr)
    info = {
        "format": CACHE_FORMAT,
        "event_width": ew,
        "event_height": eh,
        "rgb_width": int(rw),
        "rgb_height": int(rh),
        "n_events": int(events.size),
        "n_frames": int(frames.shape[0]),
        "t_first_ns": int(events["t"][0]),
        "t_last_ns": int(events["t"][-1]),
        "sensor_map": smap.to_dict(),
        "source": dict(source or {}),
    }
    with atomic_file(scene_dir / CACHE_INFO, "w") as f:
        json.dump(info, f, indent=1)
    return scene_dir / CACHE_INFO


class SceneCache:
    """One scene's cache, memory-mapped (see the module doc).

    Attributes: ``path``, ``info`` (the JSON), ``events``, ``frames``, ``frame_times_ns``,
    ``event_size`` ``(w, h)``, ``rgb_size`` ``(w, h)``, ``sensor_map``.
    """

    def __init__(self, scene_dir):
        self.path = Path(scene_dir)
        info_path = self.path / CACHE_INFO
        if not info_path.exists():
            raise DataError(
                f"{self.path}: no {CACHE_INFO} (write the corpus with `teto simulate --corpus` "
                f"or import bags with `teto corpus import`)"
            )
        try:
            self.info = json.loads(info_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{info_path}: not valid JSON ({exc})") from None
        if not isinstance(self.info, dict) or self.info.get("format") != CACHE_FORMAT:
            raise DataError(f"{info_path}: not a {CACHE_FORMAT} document")
        try:
            self.event_size = (int(self.info["event_width"]), int(self.info["event_height"]))
            self.rgb_size = (int(self.info["rgb_width"]), int(self.info["rgb_height"]))
            smap = self.info["sensor_map"]
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{info_path}: missing or bad key ({exc})") from None
        self.sensor_map = SensorMap.from_dict(smap, f"{info_path}: sensor_map")
        self.events = self._load(EVENTS_FILE)
        self.frames = self._load(FRAMES_FILE)
        self.frame_times_ns = np.asarray(self._load(TIMES_FILE), dtype=np.int64)
        if self.events.dtype != EVENT_DTYPE:
            raise DataError(
                f"{self.path / EVENTS_FILE}: dtype {self.events.dtype} is not EVENT_DTYPE"
            )
        rw, rh = self.rgb_size
        if (
            self.frames.shape[1:] != (rh, rw, 3)
            or self.frames.shape[0] != self.frame_times_ns.shape[0]
        ):
            raise DataError(
                f"{self.path}: frames {self.frames.shape} and times "
                f"{self.frame_times_ns.shape} do not match "
                f"{CACHE_INFO} (rgb {rw}x{rh})"
            )
        self._t = np.ascontiguousarray(self.events["t"])  # searchsorted needs a contiguous copy
        self._gt = None

    def _load(self, name):
        p = self.path / name
        if not p.exists():
            raise DataError(f"{p}: missing (the scene cache is incomplete)")
        try:
            return np.load(p, mmap_mode="r")
        except ValueError as exc:
            raise DataError(f"{p}: not a readable .npy file ({exc})") from None

    @property
    def n_frames(self) -> int:
        """Number of RGB frames."""
        return int(self.frame_times_ns.shape[0])

    def count_before(self, t_ns) -> np.ndarray:
        """Number of events with ``t <= t_ns`` (array-valued)."""
        return np.searchsorted(self._t, np.asarray(t_ns, np.int64), side="right")

    def events_before(self, t_ns: int, n: int) -> np.ndarray:
        """The newest ``n`` events with ``t <= t_ns`` (oldest first)."""
        j = int(self.count_before(t_ns))
        return self.events[max(0, j - int(n)) : j]

    def valid_starts(self, n_events: int) -> int:
        """First frame index with at least ``n_events`` events up to its time."""
        return int(
            np.searchsorted(self.count_before(self.frame_times_ns), int(n_events), side="left")
        )

    @property
    def ground_truth(self):
        """The simulator's :class:`~teto_ros.sim.GroundTruth` beside the scene, or None."""
        if self._gt is None:
            from teto_ros.sim.groundtruth import GT_FILENAME, load_ground_truth

            if (self.path / GT_FILENAME).exists():
                self._gt = load_ground_truth(self.path)
        return self._gt

    def rgb_crop(self, frame_idx, crop) -> np.ndarray:
        """``(T, h, w, 3)`` uint8 RGB of the event crop ``(x0, y0, w, h)`` at ``frame_idx``,
        resampled onto the event crop's grid (a plain slice for a shared sensor)."""
        x0, y0, w, h = (int(v) for v in crop)
        idx = np.asarray(frame_idx, np.int64)
        m = self.sensor_map
        if m.is_identity:
            return np.ascontiguousarray(self.frames[idx, y0 : y0 + h, x0 : x0 + w])
        import cv2

        mat = np.array([[m.sx, 0.0, m.sx * x0 + m.ox], [0.0, m.sy, m.sy * y0 + m.oy]], np.float64)
        flags = cv2.INTER_AREA if min(m.sx, m.sy) > 1.5 else cv2.INTER_LINEAR
        out = np.empty((idx.size, h, w, 3), np.uint8)
        for k, i in enumerate(idx):  # one call per frame (not per pixel)
            out[k] = cv2.warpAffine(
                np.asarray(self.frames[i]),
                mat,
                (w, h),
                flags=flags | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
        return out


@dataclass
class Sample:
    """One training sample (the interface shared with the trainer, see docs/training.md).

    Attributes:
        rgb: ``(T, 3, H, W)`` float32 in [0, 255], RGB frames at ``times_ns``, cropped.
        stacks: ``(T, B, H, W)`` float32 event stacks at ``times_ns`` (same crop).
        times_ns: ``(T,)`` int64.
        object_mask: ``(H, W)`` bool curation mask at frame 0 (None without a pool).
        gt: ``{"ground_truth": GroundTruth}`` for simulated scenes (oracle teacher and
            validation only), else None.
        meta: scene, start index, stride, crops (event and RGB coordinates), seed.
    """

    rgb: torch.Tensor
    stacks: torch.Tensor
    times_ns: torch.Tensor
    object_mask: torch.Tensor | None
    gt: dict | None
    meta: dict = field(default_factory=dict)


def load_manifest(root) -> dict:
    """Read ``ROOT/manifest.json`` (:data:`CORPUS_FORMAT`) and check its scene entries.

    Args:
        root: the corpus folder (or the manifest file itself).

    Returns:
        The manifest dict; each scene has at least ``name``, ``path``, ``split``.
    """
    root = Path(root)
    f = root / MANIFEST if root.is_dir() else root
    if not f.exists():
        raise DataError(
            f"no corpus manifest at {f} (write one with `teto simulate --corpus N --out DIR`)"
        )
    try:
        man = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{f}: not valid JSON ({exc})") from None
    if not isinstance(man, dict) or man.get("format") != CORPUS_FORMAT:
        raise DataError(f"{f}: not a {CORPUS_FORMAT} document")
    scenes = man.get("scenes")
    if not isinstance(scenes, list):
        raise DataError(f"{f}: key 'scenes' must be a list")
    for i, s in enumerate(scenes):
        if not isinstance(s, dict):
            raise DataError(f"{f}: scenes[{i}] is not a mapping")
        for k in ("name", "path", "split"):
            if k not in s:
                raise DataError(f"{f}: scenes[{i}] lacks key {k!r}")
    return man


def save_manifest(root, manifest: dict) -> Path:
    """Write ``ROOT/manifest.json`` atomically."""
    path = Path(root) / MANIFEST
    with atomic_file(path, "w") as f:
        json.dump(manifest, f, indent=1)
    return path


def _crop_hw(crop_hw) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in crop_hw)
    except (TypeError, ValueError):
        raise DataError(f"crop_hw must be (height, width), got {crop_hw!r}") from None
    if h < 8 or w < 8:
        raise DataError(f"crop_hw must be at least 8x8, got {h}x{w}")
    return h, w


class CorpusDataset(torch.utils.data.Dataset):
    """Samples of ``T`` frames from the scenes of one split of a corpus.

    Without a pool, item ``i`` is the ``i``-th (scene, start frame) pair whose window fits at
    stride 1 (and whose first frame has ``n_events`` events before it); the stride (uniform in
    1..``stride_max`` among the strides that fit) and the crop (uniform) are drawn from
    ``(seed, epoch, i)``. With a pool (:mod:`teto_ros.train.curation`), item ``i`` is pool
    entry ``i`` (its start and crop; its mask as ``object_mask``), the stride drawn likewise.

    Args:
        root: corpus folder with ``manifest.json``.
        T: frames per sample.
        stride_max: largest temporal stride S (paper: 4 at 170 fps, 2 at ~20 fps).
        crop_hw: ``(H, W)`` of the event crop.
        n_events: events per stack N (paper: 300 000).
        bins: stacks per time B (paper: 10).
        pool: a curation pool (path or loaded :class:`~teto_ros.train.curation.Pool`), or None.
        seed: base seed of the augmentation.
        split: ``"train"``, ``"val"`` or None (all scenes).
        min_events: a start frame needs this many events before it (default ``n_events // 2``:
            the first stacks of a recording are not empty).
    """

    def __init__(
        self,
        root,
        T: int = 16,
        stride_max: int = 1,
        crop_hw=(384, 512),
        n_events: int = 300_000,
        bins: int = 10,
        pool=None,
        seed: int = 0,
        split: str | None = "train",
        min_events: int | None = None,
    ):
        self.root = Path(root)
        self.T, self.stride_max = int(T), int(stride_max)
        if self.T < 2:
            raise DataError(f"T must be >= 2, got {T}")
        if self.stride_max < 1:
            raise DataError(f"stride_max must be >= 1, got {stride_max}")
        self.crop_hw = _crop_hw(crop_hw)
        self.n_events, self.bins = int(n_events), int(bins)
        if self.n_events < 1 or not 1 <= self.bins <= 30:
            raise DataError(f"need n_events >= 1 and bins in 1..30, got {n_events}, {bins}")
        self.min_events = self.n_events // 2 if min_events is None else int(min_events)
        self.seed, self.epoch, self.split = int(seed), 0, split
        man = load_manifest(self.root)
        entries = [s for s in man["scenes"] if split is None or s["split"] == split]
        if not entries:
            raise DataError(f"{self.root / MANIFEST}: no scenes in split {split!r}")
        self.scene_names = [str(s["name"]) for s in entries]
        self.scene_entries = entries
        self._caches: dict[int, SceneCache] = {}
        self._stackers: dict[tuple, ExpStacker] = {}
        h, w = self.crop_hw
        for si in range(len(entries)):  # geometry checked up front: a misfit fails at start
            c = self.cache(si)
            ew, eh = c.event_size
            if ew < w or eh < h:
                raise DataError(
                    f"{c.path}: event sensor {ew}x{eh} is smaller than crop_hw {h}x{w}"
                )
        self.pool = None
        if pool is not None:
            from teto_ros.train.curation import Pool

            self.pool = pool if isinstance(pool, Pool) else Pool.load(pool)
            self.items = self._pool_items()
        else:
            self.items = self._window_items()
        if not self.items:
            raise DataError(
                f"{self.root}: no sample fits (T={self.T}, min_events={self.min_events}) in split "
                f"{split!r}"
            )

    def cache(self, si: int) -> SceneCache:
        """The (lazily opened) cache of scene ``si``."""
        c = self._caches.get(si)
        if c is None:
            c = self._caches[si] = SceneCache(self.root / self.scene_entries[si]["path"])
        return c

    def _window_items(self):
        items = []
        for si in range(len(self.scene_entries)):
            c = self.cache(si)
            first = c.valid_starts(self.min_events)
            items += [(si, s, None) for s in range(first, c.n_frames - (self.T - 1))]
        return items

    def _pool_items(self):
        by_name = {n: i for i, n in enumerate(self.scene_names)}
        items = []
        for k, e in enumerate(self.pool.entries):
            si = by_name.get(e.scene)
            if si is None:
                continue  # another split's scene
            if (e.crop[3], e.crop[2]) != self.crop_hw:
                raise DataError(
                    f"{self.pool.path}: entry {k} crop {e.crop[3]}x{e.crop[2]} != crop_hw "
                    f"{self.crop_hw[0]}x{self.crop_hw[1]} (curate with the training crop)"
                )
            if e.start + self.T - 1 >= self.cache(si).n_frames:
                raise DataError(
                    f"{self.pool.path}: entry {k} start {e.start} + T={self.T} passes the end "
                    f"of scene {e.scene}"
                )
            items.append((si, e.start, k))
        return items

    def __getstate__(self) -> dict:
        """Pickle without the opened caches and stackers (DataLoader workers under spawn and
        torchrun ranks reopen the memory maps instead of copying the arrays)."""
        state = dict(self.__dict__)
        state["_caches"], state["_stackers"] = {}, {}
        return state

    def set_epoch(self, epoch: int) -> None:
        """Draw new strides and crops (call once per epoch, as DistributedSampler does)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def sequence_of(self, i: int) -> int:
        """Scene index of item ``i`` (for the motion-weighted sampler)."""
        return self.items[i][0]

    def _stacker(self, size) -> ExpStacker:
        key = (size, self.n_events, self.bins)
        st = self._stackers.get(key)
        if st is None:
            st = self._stackers[key] = ExpStacker(
                size[0], size[1], n=self.n_events, bins=self.bins
            )
        return st

    def __getitem__(self, i: int) -> Sample:
        si, start, pk = self.items[int(i)]
        c = self.cache(si)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, int(i)]))
        fits = (c.n_frames - 1 - start) // (self.T - 1)
        stride = int(rng.integers(1, max(1, min(self.stride_max, fits)) + 1))
        h, w = self.crop_hw
        ew, eh = c.event_size
        if pk is None:
            crop = (int(rng.integers(0, ew - w + 1)), int(rng.integers(0, eh - h + 1)), w, h)
            mask = None
        else:
            e = self.pool.entries[pk]
            crop, mask = tuple(e.crop), torch.from_numpy(np.ascontiguousarray(e.mask, dtype=bool))
        return self.make_sample(
            si, start, stride, crop, mask, seed=[self.seed, self.epoch, int(i)]
        )

    def make_sample(self, si: int, start: int, stride: int, crop, mask=None, seed=None) -> Sample:
        """The sample of scene ``si`` at frames ``start + stride * k`` (k < T) and event crop
        ``(x0, y0, w, h)``; used by ``__getitem__``, curation and validation."""
        c = self.cache(si)
        x0, y0, w, h = (int(v) for v in crop)
        idx = start + stride * np.arange(self.T)
        if start < 0 or idx[-1] >= c.n_frames:
            raise DataError(f"{c.path}: frames {start}..{idx[-1]} outside 0..{c.n_frames - 1}")
        times = c.frame_times_ns[idx]
        stacker = self._stacker(c.event_size)
        stacks = np.empty((self.T, self.bins, h, w), np.float32)
        for k, t in enumerate(times):  # one vectorised stack per frame time
            full = stacker(c.events_before(int(t), self.n_events))  # (H, W, B) view
            stacks[k] = full[y0 : y0 + h, x0 : x0 + w].transpose(2, 0, 1)
        rgb = c.rgb_crop(idx, crop)  # (T, h, w, 3) uint8
        gt = c.ground_truth
        meta = {
            "scene": self.scene_names[si],
            "scene_index": int(si),
            "start": int(start),
            "stride": int(stride),
            "frame_indices": idx.tolist(),
            "crop": [x0, y0, w, h],
            "rgb_crop": list(c.sensor_map.crop_to_rgb((x0, y0, w, h))),
            "event_size": list(c.event_size),
            "n_events": self.n_events,
            "bins": self.bins,
            "seed": seed,
        }
        return Sample(
            rgb=torch.from_numpy(rgb).permute(0, 3, 1, 2).float(),
            stacks=torch.from_numpy(stacks),
            times_ns=torch.from_numpy(np.asarray(times, np.int64).copy()),
            object_mask=mask,
            gt=None if gt is None else {"ground_truth": gt},
            meta=meta,
        )


def collate_samples(samples: list[Sample]) -> dict:
    """Stack samples into a batch.

    Args:
        samples: samples of one shape.

    Returns:
        ``{"rgb": (Bt, T, 3, H, W), "stacks": (Bt, T, B, H, W), "times_ns": (Bt, T),
        "object_mask": (Bt, H, W) bool or None, "has_mask": (Bt,) bool, "gt": [dict | None],
        "meta": [dict]}``. ``object_mask`` is None when no sample has one; samples without a
        mask get an all-False mask and ``has_mask`` False.
    """
    if not samples:
        raise DataError("collate_samples: empty batch")
    shapes = {tuple(s.stacks.shape) for s in samples}
    if len(shapes) != 1:
        raise DataError(f"collate_samples: samples of different shapes {sorted(shapes)}")
    has = torch.tensor([s.object_mask is not None for s in samples])
    mask = None
    if bool(has.any()):
        h, w = samples[0].stacks.shape[-2:]
        mask = torch.stack(
            [
                s.object_mask if s.object_mask is not None else torch.zeros(h, w, dtype=torch.bool)
                for s in samples
            ]
        )
    return {
        "rgb": torch.stack([s.rgb for s in samples]),
        "stacks": torch.stack([s.stacks for s in samples]),
        "times_ns": torch.stack([s.times_ns for s in samples]),
        "object_mask": mask,
        "has_mask": has,
        "gt": [s.gt for s in samples],
        "meta": [s.meta for s in samples],
    }
