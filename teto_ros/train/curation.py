"""Motion-aware curation and query allocation, as the paper's appendix ("Details on
motion-aware query sampling") describes them.

For every start frame of a scene (every ``every``-th):

1. Event-density crops: the events of the window are counted in square patches (``patch`` px,
   64 in the appendix: "a 64x64 patch grid"); the 3 densest patch centres become crop centres
   (crop clamped inside the sensor; identical crops once); the crop is mapped to RGB pixels by
   the scene's :class:`~teto_ros.train.data.SensorMap`.
2. The teacher runs on the crop's RGB frames. Valid flow vectors are collected at frames
   ``t in {2, 4, ..., 14}``: visibility >= 0.5, confidence >= 0.3, |flow| >= 0.5 px; above
   20 000 points a confidence-weighted subsample is kept.
3. A global affine model is fitted by two-pass RANSAC (2.0 px): a RANSAC fit on all points,
   then the 20 % of points with the largest error under it are dropped and RANSAC refits.
   Our reading of "collect across frames" for one model: each vector is scaled to the
   reference frame (``F_t * t_ref / t``, the largest collected t), so one affine flow field
   ``A [x, 1]`` of the reference frame is fitted from all of them.
4. Residual ``r = |F_ref(x) - A [x, 1]|`` at the reference frame, gated by
   ``g = 1[v >= 0.5] clip(c, 0, 1)^2``; threshold ``median(r g) + 4.0 * 1.4826 * MAD(r g)``;
   opening (3x3 ellipse), closing (7x7 ellipse), connected components < 200 px removed.
5. A crop enters the pool when its mask covers >= 5 % of it. A scene's motion ratio is the
   fraction of its curated start frames with at least one pool entry.

Training draws scenes with ``softmax(motion ratio / 2.0)`` (:class:`MotionSampler`) and takes
90 % of the query points from the entry's mask, 10 % uniformly, from a configurable step on
(paper: 6000; :func:`allocate_queries`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from teto_ros.io.atomic import atomic_file
from teto_ros.train.data import DataError

POOL_FORMAT = "teto_ros.train.pool/1"
# the appendix's constants
PATCH_PX = 64
TOP_PATCHES = 3
FLOW_TIMES = (2, 4, 6, 8, 10, 12, 14)
MIN_VIS = 0.5
MIN_CONF = 0.3
MIN_FLOW_PX = 0.5
MAX_POINTS = 20_000
RANSAC_PX = 2.0
DROP_WORST = 0.2
GATE_POWER = 2.0
MAD_K = 4.0
MAD_SCALE = 1.4826
OPEN_PX = 3
CLOSE_PX = 7
MIN_COMPONENT_PX = 200
MIN_MASK_FRACTION = 0.05
TEMPERATURE = 2.0
OBJECT_FRACTION = 0.9
SWITCH_STEP = 6000


@dataclass
class PoolEntry:
    """One curated training entry.

    Attributes:
        scene: scene name (manifest).
        start: start frame index.
        crop: ``(x0, y0, w, h)`` in event pixels.
        mask: ``(h, w)`` bool object-motion mask of frame ``start``.
        ratio: the mask's area fraction.
        rgb_crop: the crop in RGB pixels ``(x0, y0, w, h)``.
    """

    scene: str
    start: int
    crop: tuple
    mask: np.ndarray
    ratio: float
    rgb_crop: tuple = ()


@dataclass
class Pool:
    """A curation pool: entries plus each scene's motion ratio, saved as one ``.npz``."""

    entries: list[PoolEntry]
    motion_ratio: dict[str, float]
    params: dict = field(default_factory=dict)
    path: Path | None = None

    def save(self, path) -> Path:
        """Write the pool atomically (entries as JSON, masks bit-packed)."""
        path = Path(path)
        meta = {
            "format": POOL_FORMAT,
            "params": self.params,
            "motion_ratio": self.motion_ratio,
            "entries": [
                {
                    "scene": e.scene,
                    "start": int(e.start),
                    "crop": [int(v) for v in e.crop],
                    "ratio": float(e.ratio),
                    "rgb_crop": [float(v) for v in e.rgb_crop],
                }
                for e in self.entries
            ],
        }
        masks = [np.packbits(np.asarray(e.mask, bool).ravel()) for e in self.entries]
        with atomic_file(path) as f:
            np.savez_compressed(
                f,
                meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
                masks=np.concatenate(masks) if masks else np.zeros(0, np.uint8),
            )
        self.path = path
        return path

    @classmethod
    def load(cls, path) -> "Pool":
        """Read a pool written by :meth:`save` (refuses other files with the reason)."""
        path = Path(path)
        if not path.exists():
            raise DataError(f"no pool at {path} (write one with `teto curate`)")
        try:
            with np.load(path) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                bits = z["masks"]
        except (OSError, ValueError, KeyError) as exc:
            raise DataError(f"{path}: not a curation pool ({exc})") from None
        if meta.get("format") != POOL_FORMAT:
            raise DataError(f"{path}: not a {POOL_FORMAT} file")
        entries, off = [], 0
        for i, d in enumerate(meta["entries"]):
            try:
                x0, y0, w, h = (int(v) for v in d["crop"])
                nbytes = (w * h + 7) // 8
                mask = np.unpackbits(bits[off : off + nbytes])[: w * h].reshape(h, w).astype(bool)
            except (KeyError, ValueError, TypeError) as exc:
                raise DataError(f"{path}: entry {i} is damaged ({exc})") from None
            off += nbytes
            entries.append(
                PoolEntry(
                    d["scene"],
                    int(d["start"]),
                    (x0, y0, w, h),
                    mask,
                    float(d["ratio"]),
                    tuple(d.get("rgb_crop", ())),
                )
            )
        if off != bits.size:
            raise DataError(f"{path}: mask data does not match the entries")
        return cls(
            entries,
            {k: float(v) for k, v in meta["motion_ratio"].items()},
            meta.get("params", {}),
            path,
        )


# -- 1. event-density crops ----------------------------------------------------------------
def density_crops(
    events: np.ndarray, event_size, crop_wh, patch: int = PATCH_PX, top: int = TOP_PATCHES
) -> list[tuple[int, int, int, int]]:
    """Crops centred on the ``top`` densest ``patch`` x ``patch`` event patches.

    Args:
        events: the window's events (``x``, ``y`` fields).
        event_size: sensor ``(width, height)``.
        crop_wh: crop ``(w, h)``.
        patch: patch side in pixels.
        top: number of patches.

    Returns:
        Distinct ``(x0, y0, w, h)`` crops inside the sensor, densest patch first.
    """
    ew, eh = (int(v) for v in event_size)
    w, h = (int(v) for v in crop_wh)
    nx, ny = -(-ew // patch), -(-eh // patch)
    counts = np.bincount(
        (events["y"] // patch).astype(np.int64) * nx + events["x"] // patch, minlength=nx * ny
    )
    order = np.argsort(-counts, kind="stable")[:top]
    crops = []
    for p in order:
        if counts[p] == 0:
            break
        cx = (p % nx) * patch + min(patch, ew - (p % nx) * patch) / 2.0
        cy = (p // nx) * patch + min(patch, eh - (p // nx) * patch) / 2.0
        x0 = int(np.clip(round(cx - w / 2.0), 0, ew - w))
        y0 = int(np.clip(round(cy - h / 2.0), 0, eh - h))
        if (x0, y0, w, h) not in crops:
            crops.append((x0, y0, w, h))
    return crops


# -- 2. valid flow vectors --------------------------------------------------------------------
def valid_flow_points(flow, vis, conf, times=FLOW_TIMES, rng=None, max_points: int = MAX_POINTS):
    """Valid teacher vectors of frames ``times``, scaled to the reference (largest) time.

    Args:
        flow: ``(T, 2, H, W)`` displacement from frame 0.
        vis: ``(T, H, W)``.
        conf: ``(T, H, W)``.
        times: the frames to collect (those < T are used).
        rng: numpy Generator for the confidence-weighted subsample.
        max_points: subsample above this many points.

    Returns:
        ``(xy (n, 2), flow_ref (n, 2), conf (n,), t_ref)``; ``t_ref`` is None when no frame of
        ``times`` exists.
    """
    flow, vis, conf = (np.asarray(a, np.float32) for a in (flow, vis, conf))
    ts = [t for t in times if 0 < t < flow.shape[0]]
    if not ts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), None
    t_ref = max(ts)
    h, w = flow.shape[2:]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xs, fs, cs = [], [], []
    for t in ts:
        f = flow[t]
        ok = (vis[t] >= MIN_VIS) & (conf[t] >= MIN_CONF) & (np.hypot(f[0], f[1]) >= MIN_FLOW_PX)
        xs.append(np.stack([xx[ok], yy[ok]], 1))
        fs.append(np.stack([f[0][ok], f[1][ok]], 1) * (t_ref / t))
        cs.append(conf[t][ok])
    xy, fl, cf = np.concatenate(xs), np.concatenate(fs), np.concatenate(cs)
    if xy.shape[0] > max_points:
        rng = rng or np.random.default_rng(0)
        p = cf.astype(np.float64) + 1e-12
        keep = rng.choice(xy.shape[0], max_points, replace=False, p=p / p.sum())
        xy, fl, cf = xy[keep], fl[keep], cf[keep]
    return xy, fl, cf, t_ref


# -- 3. two-pass RANSAC affine ----------------------------------------------------------------
def fit_affine_flow(
    xy: np.ndarray,
    fl: np.ndarray,
    thresh: float = RANSAC_PX,
    drop: float = DROP_WORST,
    seed: int = 0,
) -> np.ndarray | None:
    """Two-pass RANSAC fit of an affine flow field ``flow(x) ~ A [x, 1]``.

    Args:
        xy: ``(n, 2)`` points.
        fl: ``(n, 2)`` flow vectors at them.
        thresh: RANSAC reprojection threshold (px).
        drop: fraction of the worst points (under the first fit) dropped before the second.
        seed: OpenCV's RNG seed (reproducible fits).

    Returns:
        ``A`` (2, 3) float64 or None (fewer than 3 points, or no model found).
    """
    if xy.shape[0] < 3:
        return None
    src = np.ascontiguousarray(xy, np.float32)
    dst = np.ascontiguousarray(xy + fl, np.float32)
    cv2.setRNGSeed(int(seed))
    m, _ = cv2.estimateAffine2D(
        src,
        dst,
        method=cv2.RANSAC,
        ransacReprojThreshold=thresh,
        maxIters=2000,
        confidence=0.999,
        refineIters=10,
    )
    if m is None:
        return None
    err = np.linalg.norm(src @ m[:, :2].T + m[:, 2] - dst, axis=1)
    keep = np.argsort(err, kind="stable")[: max(3, int(round((1.0 - drop) * len(err))))]
    cv2.setRNGSeed(int(seed) + 1)
    m2, _ = cv2.estimateAffine2D(
        src[keep],
        dst[keep],
        method=cv2.RANSAC,
        ransacReprojThreshold=thresh,
        maxIters=2000,
        confidence=0.999,
        refineIters=10,
    )
    m = m if m2 is None else m2
    a = m.astype(np.float64).copy()
    a[0, 0] -= 1.0  # position map x -> x' to flow field x -> x' - x
    a[1, 1] -= 1.0
    return a


# -- 4. object-motion mask ---------------------------------------------------------------------
def ellipse(k: int) -> np.ndarray:
    """A ``k`` x ``k`` elliptical structuring element (OpenCV's)."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def object_mask(flow_ref, vis_ref, conf_ref, affine, min_component: int = MIN_COMPONENT_PX):
    """The object-motion mask of one frame from the residual to the affine (ego) flow.

    Args:
        flow_ref: ``(2, H, W)`` teacher flow at the reference frame.
        vis_ref: ``(H, W)`` teacher visibility there.
        conf_ref: ``(H, W)`` teacher confidence there.
        affine: ``(2, 3)`` flow field from :func:`fit_affine_flow`.
        min_component: smaller connected components are removed (px).

    Returns:
        ``(mask (H, W) bool, gated residual (H, W) float32, threshold)``.
    """
    f = np.asarray(flow_ref, np.float64)
    h, w = f.shape[1:]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ax = affine[0, 0] * xx + affine[0, 1] * yy + affine[0, 2]
    ay = affine[1, 0] * xx + affine[1, 1] * yy + affine[1, 2]
    r = np.hypot(f[0] - ax, f[1] - ay)
    gate = (np.asarray(vis_ref) >= MIN_VIS) * np.clip(
        np.asarray(conf_ref, np.float64), 0, 1
    ) ** GATE_POWER
    rg = (r * gate).astype(np.float32)
    med = float(np.median(rg))
    tau = med + MAD_K * MAD_SCALE * float(np.median(np.abs(rg - med)))
    m = (rg > tau).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, ellipse(OPEN_PX))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, ellipse(CLOSE_PX))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_component
    return keep[lab], rg, tau


# -- 5. the pool ------------------------------------------------------------------------------
def curate_window(
    flow,
    vis,
    conf,
    min_fraction: float = MIN_MASK_FRACTION,
    seed: int = 0,
    min_component: int = MIN_COMPONENT_PX,
):
    """Steps 2-5 for one crop's teacher output.

    Args:
        flow: ``(T, 2, H, W)``.
        vis: ``(T, H, W)``.
        conf: ``(T, H, W)``.
        min_fraction: keep the crop when the mask covers at least this fraction.
        seed: subsample and RANSAC seed.
        min_component: see :func:`object_mask`.

    Returns:
        ``(mask or None, info dict)``: the mask when the crop is kept.
    """
    rng = np.random.default_rng(seed)
    xy, fl, _, t_ref = valid_flow_points(flow, vis, conf, rng=rng)
    info = {"points": int(xy.shape[0]), "t_ref": t_ref}
    affine = fit_affine_flow(xy, fl, seed=seed) if t_ref is not None else None
    if affine is None:
        return None, {**info, "reason": "no affine fit (too few valid vectors)"}
    mask, rg, tau = object_mask(
        np.asarray(flow)[t_ref],
        np.asarray(vis)[t_ref],
        np.asarray(conf)[t_ref],
        affine,
        min_component,
    )
    frac = float(mask.mean())
    info.update({"affine": affine.tolist(), "threshold": tau, "fraction": frac, "residual": rg})
    return (mask if frac >= min_fraction else None), info


def curate(
    dataset,
    teacher,
    *,
    every: int = 1,
    patch: int = PATCH_PX,
    seed: int = 0,
    previews=None,
    max_previews: int = 50,
    log=None,
) -> Pool:
    """Curate a dataset's scenes (its split, T and crop size) into a :class:`Pool`.

    Args:
        dataset: a :class:`~teto_ros.train.data.CorpusDataset` without a pool.
        teacher: a teacher (``make_teacher``).
        every: curate every ``every``-th start frame.
        patch: density patch side (px).
        seed: seed of the subsampling and RANSAC.
        previews: folder for PNG previews (mask over frame 0 | residual), or None.
        max_previews: at most this many previews.
        log: optional callable receiving one line per scene.

    Returns:
        The pool (not yet saved).
    """
    from teto_ros.train.data import collate_samples

    h, w = dataset.crop_hw
    entries, ratios = [], {}
    n_prev = 0
    starts_by_scene: dict[int, list[int]] = {}
    for si, start, _ in dataset.items:
        starts_by_scene.setdefault(si, []).append(start)
    for si, starts in starts_by_scene.items():
        c = dataset.cache(si)
        name = dataset.scene_names[si]
        starts = starts[:: max(1, int(every))]
        hit = 0
        for start in starts:
            t0 = int(c.frame_times_ns[start])
            t1 = int(c.frame_times_ns[start + dataset.T - 1])
            a, b = c.count_before(t0), c.count_before(t1)
            found = False
            for crop in density_crops(c.events[a:b], c.event_size, (w, h), patch=patch):
                s = dataset.make_sample(si, start, 1, crop)
                out = teacher(collate_samples([s]))
                mask, info = curate_window(
                    out.flow[0].numpy(), out.vis[0].numpy(), out.conf[0].numpy(), seed=seed
                )
                if mask is None:
                    continue
                found = True
                entries.append(
                    PoolEntry(
                        name,
                        int(start),
                        tuple(crop),
                        mask,
                        float(mask.mean()),
                        tuple(s.meta["rgb_crop"]),
                    )
                )
                if previews is not None and n_prev < max_previews:
                    write_preview(
                        Path(previews) / f"{name}_{start:05d}_{len(entries) - 1:05d}.png",
                        s.rgb[0],
                        mask,
                        info["residual"],
                    )
                    n_prev += 1
            hit += found
        ratios[name] = hit / len(starts) if starts else 0.0
        if log is not None:
            log(f"{name}: {hit}/{len(starts)} start frames with object motion")
    params = {
        "T": dataset.T,
        "crop_hw": list(dataset.crop_hw),
        "every": int(every),
        "patch": int(patch),
        "teacher": getattr(teacher, "name", "?"),
        "teacher_config": getattr(teacher, "config", {}),
        "split": dataset.split,
        "root": str(dataset.root),
    }
    return Pool(entries, ratios, params)


def write_preview(path, rgb0: torch.Tensor, mask: np.ndarray, residual: np.ndarray) -> Path:
    """PNG: frame 0 with the mask tinted red and outlined | the gated residual (grey)."""
    img = rgb0.permute(1, 2, 0).clamp(0, 255).to(torch.uint8).numpy().copy()
    tint = img.copy()
    tint[mask] = (0.5 * tint[mask] + [127, 0, 0]).astype(np.uint8)
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, ellipse(3)) > 0
    tint[edge] = (255, 0, 0)
    r = np.asarray(residual, np.float32)
    r = (255 * r / max(float(r.max()), 1e-6)).astype(np.uint8)
    both = np.concatenate([tint, np.repeat(r[..., None], 3, 2)], 1)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(both, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError(f"{path}: PNG encoding failed")
    with atomic_file(path) as f:
        f.write(buf.tobytes())
    return Path(path)


# -- training-time sampling -------------------------------------------------------------------
def sequence_probabilities(ratios, temperature: float = TEMPERATURE) -> np.ndarray:
    """``softmax(ratio / temperature)`` over sequences."""
    z = np.asarray(ratios, np.float64) / float(temperature)
    e = np.exp(z - z.max())
    return e / e.sum()


class MotionSampler(torch.utils.data.Sampler):
    """Draws dataset items: a sequence by ``softmax(motion ratio / 2.0)``, then one of its
    items uniformly (with replacement; ``num_samples`` per epoch).

    Args:
        dataset: a :class:`~teto_ros.train.data.CorpusDataset` with a pool.
        num_samples: items per epoch.
        temperature: softmax temperature (paper: 2.0).
        seed: base seed; ``set_epoch`` varies the draws.
    """

    def __init__(self, dataset, num_samples: int, temperature: float = TEMPERATURE, seed: int = 0):
        if dataset.pool is None:
            raise DataError("MotionSampler: the dataset has no curation pool")
        self.num_samples, self.seed, self.epoch = int(num_samples), int(seed), 0
        by_seq: dict[int, list[int]] = {}
        for i in range(len(dataset)):
            by_seq.setdefault(dataset.sequence_of(i), []).append(i)
        self.sequences = sorted(by_seq)
        self.items = [np.array(by_seq[s]) for s in self.sequences]
        ratio = [
            dataset.pool.motion_ratio.get(dataset.scene_names[s], 0.0) for s in self.sequences
        ]
        self.probs = sequence_probabilities(ratio, temperature)

    def set_epoch(self, epoch: int) -> None:
        """New draws for another epoch."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self):
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, 5]))
        seq = rng.choice(len(self.sequences), self.num_samples, p=self.probs)
        for s in seq:
            yield int(self.items[s][rng.integers(len(self.items[s]))])


def allocate_queries(
    n: int,
    hw,
    mask=None,
    step: int = 0,
    switch_step: int = SWITCH_STEP,
    object_fraction: float = OBJECT_FRACTION,
    generator=None,
) -> torch.Tensor:
    """Query pixels of frame 0: ``round(object_fraction n)`` from ``mask`` and the rest
    uniform over the frame once ``step >= switch_step``; all uniform before, or without a
    (non-empty) mask.

    Args:
        n: number of queries.
        hw: ``(H, W)``.
        mask: ``(H, W)`` bool tensor or None.
        step: the training step.
        switch_step: first step of the motion-aware allocation (paper: 6000).
        object_fraction: share of queries from the mask (paper: 0.9).
        generator: torch Generator.

    Returns:
        ``(n, 2)`` float32 pixel centres ``(x, y)``; the mask queries first.
    """
    h, w = (int(v) for v in hw)
    n_obj = 0
    if mask is not None and step >= switch_step:
        idx = torch.nonzero(torch.as_tensor(mask, dtype=torch.bool).reshape(-1)).squeeze(1)
        if idx.numel():
            n_obj = int(round(object_fraction * n))
            pick_obj = idx[torch.randint(idx.numel(), (n_obj,), generator=generator)]
    pick = torch.randint(h * w, (n - n_obj,), generator=generator)
    if n_obj:
        pick = torch.cat([pick_obj, pick])
    return torch.stack([(pick % w).float(), (pick // w).float()], 1)
