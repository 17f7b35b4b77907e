"""Training corpora: many simulated scenes from seeds (``teto simulate --corpus``), and user
bags with an event and an image topic (``teto corpus import``).

Every scene becomes a folder with a scene cache (:mod:`teto_ros.train.data`); a simulated
scene's folder is also its rosbag2 bag with ``ground_truth.json`` beside it, so ``teto track``
and the evaluation read it like any simulated bag. The corpus folder's ``manifest.json`` lists
the scenes, their split (``train`` / ``val``) and the parameters each was made with.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import time
from pathlib import Path

import numpy as np

from teto_ros.train.data import (
    CACHE_INFO,
    CORPUS_FORMAT,
    DataError,
    SceneCache,
    SensorMap,
    load_manifest,
    save_manifest,
    write_scene_cache,
)

# what the corpus varies per scene (the issue: textures, speeds, object counts, event rates)
PRESET_WEIGHTS = {"ego_objects": 0.6, "objects_only": 0.25, "ego_only": 0.15}
BACKGROUNDS = ("mixed", "noise", "blobs", "checker")
SPEED_RANGE = (0.6, 2.0)  # log-uniform scale on all motions
CONTRAST_RANGE = (0.12, 0.3)  # threshold C (ON = OFF): lower C, more events
NOISE_RANGE = (0.05, 1.0)  # background noise events per pixel per second, log-uniform
CELL_RANGE = (16.0, 40.0)  # background texture feature size (px at 640 wide)
OBJECTS_RANGE = (1, 4)  # objects in presets that have them


def _log_uniform(rng, lo, hi) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def scene_specs(
    n: int,
    *,
    seed: int = 0,
    width: int = 160,
    height: int = 128,
    fps_range=(20.0, 170.0),
    frames: int = 48,
    n_val: int = 0,
    warmup_s: float = 0.2,
) -> list[dict]:
    """The parameters of ``n`` corpus scenes, reproducible from ``seed``.

    Args:
        n: number of scenes.
        seed: corpus seed; scene ``i`` draws its parameters from ``(seed, i)``.
        width: sensor width (events and RGB share the sensor).
        height: sensor height.
        fps_range: RGB frame rate, log-uniform in ``[lo, hi]`` (paper's data: 20 and 170 fps).
        frames: RGB frames per scene (the duration is ``(frames - 1) / fps``).
        n_val: the last ``n_val`` scenes are the held-aside validation split.
        warmup_s: events simulated before the first RGB frame (so that the first frames have
            an event history to stack, as a running sensor does).

    Returns:
        One JSON-able dict per scene (``name``, ``split``, ``preset``, ``seed``, ``frame_rate``,
        ``warmup_s``, ``overrides`` for ``make_scene``, ``sim`` for ``simulate``).
    """
    n, frames, n_val = int(n), int(frames), int(n_val)
    if n < 1:
        raise ValueError(f"--corpus must be >= 1, got {n}")
    if not 0 <= n_val <= n:
        raise ValueError(f"--val must be in 0..{n}, got {n_val}")
    if not (math.isfinite(warmup_s) and warmup_s >= 0):
        raise ValueError(f"--corpus-warmup must be >= 0, got {warmup_s}")
    if frames < 2:
        raise ValueError(f"--corpus-frames must be >= 2, got {frames}")
    lo, hi = (float(v) for v in fps_range)
    if not (0 < lo <= hi):
        raise ValueError(f"--frame-rate-range must be 0 < LO <= HI, got {lo} {hi}")
    presets = list(PRESET_WEIGHTS)
    p = np.array([PRESET_WEIGHTS[k] for k in presets])
    specs = []
    for i in range(n):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), i, 11]))
        preset = presets[int(rng.choice(len(presets), p=p / p.sum()))]
        fps = _log_uniform(rng, lo, hi)
        overrides = {
            "speed": round(_log_uniform(rng, *SPEED_RANGE), 4),
            "background_texture": BACKGROUNDS[int(rng.integers(len(BACKGROUNDS)))],
            "texture_cell": round(float(rng.uniform(*CELL_RANGE)), 2),
        }
        if preset != "ego_only":
            overrides["n_objects"] = int(rng.integers(OBJECTS_RANGE[0], OBJECTS_RANGE[1] + 1))
        c = round(float(rng.uniform(*CONTRAST_RANGE)), 4)
        specs.append(
            {
                "name": f"scene_{i:04d}",
                "path": f"scene_{i:04d}",
                "split": "val" if i >= n - n_val else "train",
                "preset": preset,
                "seed": int(rng.integers(0, 2**31 - 1)),
                "width": int(width),
                "height": int(height),
                "frame_rate": round(fps, 3),
                "frames": frames,
                "warmup_s": float(warmup_s),
                "overrides": overrides,
                "sim": {
                    "contrast_on": c,
                    "contrast_off": c,
                    "noise_rate_hz": round(_log_uniform(rng, *NOISE_RANGE), 4),
                },
            }
        )
    return specs


def simulate_scene(
    spec: dict, scene_dir, *, write_bag: bool = True, storage: str = "mcap"
) -> dict:
    """Simulate one corpus scene and write its folder (bag + ground truth + scene cache).

    The folder is built under a temporary name and renamed when complete.

    Args:
        spec: one entry of :func:`scene_specs`.
        scene_dir: the scene folder to create (must not exist).
        write_bag: also write the rosbag2 bag (off: cache and ground truth only).
        storage: bag storage, ``mcap`` or ``sqlite3``.

    Returns:
        The manifest entry: ``spec`` plus ``n_events``, ``event_rate_hz``, ``n_frames``,
        ``wall_s``.
    """
    from teto_ros.sim import make_scene, simulate
    from teto_ros.sim.groundtruth import GT_FILENAME
    from teto_ros.sim.record import write_sim_bag

    scene_dir = Path(scene_dir)
    tmp = scene_dir.parent / ".partial" / scene_dir.name  # the bag's files are named after it
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = make_scene(
        spec["preset"],
        width=spec["width"],
        height=spec["height"],
        seed=spec["seed"],
        **spec["overrides"],
    )
    fps = spec["frame_rate"]
    k0 = int(
        math.ceil(spec.get("warmup_s", 0.0) * fps - 1e-9)
    )  # frames inside the warm-up: dropped
    # the last frame at (k0 + frames - 1) / fps: simulate a hair longer so float rounding keeps it
    res = simulate(scene, (k0 + spec["frames"] - 1) / fps + 1e-6, frame_rate=fps, **spec["sim"])
    res.frames, res.frame_times_ns = res.frames[k0:], res.frame_times_ns[k0:]
    res.gt.frame_times_ns = res.frame_times_ns
    if write_bag:
        write_sim_bag(res, tmp, storage=storage)
    else:
        tmp.mkdir(parents=True)
        res.gt.save(tmp / GT_FILENAME)
    write_scene_cache(
        tmp,
        res.events,
        res.frames,
        res.frame_times_ns,
        (scene.width, scene.height),
        sensor_map=SensorMap(),
        source={"simulator": spec, "bag": bool(write_bag)},
    )
    tmp.rename(scene_dir)
    with contextlib.suppress(OSError):
        tmp.parent.rmdir()
    return {
        **spec,
        "n_events": int(res.events.size),
        "event_rate_hz": round(float(res.stats["event_rate_hz"])),
        "n_frames": int(len(res.frame_times_ns)),
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def write_corpus(
    out,
    specs: list[dict],
    *,
    write_bag: bool = True,
    storage: str = "mcap",
    progress: bool = False,
    log=None,
) -> dict:
    """Simulate every scene of ``specs`` into ``out`` and write ``out/manifest.json``.

    Resumable: a scene folder that is already complete (its ``scene_cache.json`` holds the same
    spec) is kept; the manifest is rewritten after every scene.

    Args:
        out: corpus folder (created).
        specs: from :func:`scene_specs`.
        write_bag: write each scene's bag (else only the cache and the ground truth).
        storage: bag storage.
        progress: a tqdm bar on stderr.
        log: optional callable receiving one line per scene.

    Returns:
        The manifest.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format": CORPUS_FORMAT, "created_by": "teto simulate --corpus", "scenes": []}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="scene", desc="corpus")
    try:
        for spec in specs:
            d = out / spec["path"]
            entry = _existing_entry(d, spec)
            if entry is None:
                if d.exists():
                    shutil.rmtree(d)
                entry = simulate_scene(spec, d, write_bag=write_bag, storage=storage)
                if log is not None:
                    log(
                        f"{spec['name']}: {entry['n_events']} events, "
                        f"{entry['n_frames']} frames at "
                        f"{spec['frame_rate']} fps, {entry['wall_s']} s"
                    )
            manifest["scenes"].append(entry)
            save_manifest(out, manifest)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return manifest


def _existing_entry(d: Path, spec: dict) -> dict | None:
    if not (d / CACHE_INFO).exists():
        return None
    try:
        c = SceneCache(d)
    except DataError:
        return None
    if c.info.get("source", {}).get("simulator") != spec:
        return None
    n = int(c.info["n_events"])
    span = max((c.info["t_last_ns"] - c.info["t_first_ns"]) * 1e-9, 1e-9)
    return {
        **spec,
        "n_events": n,
        "event_rate_hz": round(n / span),
        "n_frames": c.n_frames,
        "wall_s": 0.0,
    }


def corpus_summary(manifest: dict) -> dict:
    """Counts of a manifest: scenes per split, frames, events, frame-rate range."""
    sc = manifest["scenes"]
    fps = [s.get("frame_rate") for s in sc if s.get("frame_rate")]
    return {
        "scenes": len(sc),
        "train": sum(s["split"] == "train" for s in sc),
        "val": sum(s["split"] == "val" for s in sc),
        "frames": int(sum(s.get("n_frames", 0) for s in sc)),
        "events": int(sum(s.get("n_events", 0) for s in sc)),
        "fps_min": min(fps) if fps else None,
        "fps_max": max(fps) if fps else None,
    }


__all__ = ["corpus_summary", "load_manifest", "scene_specs", "simulate_scene", "write_corpus"]
