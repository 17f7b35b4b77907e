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
    try:  # an error or a stop signal leaves no half-written scene behind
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
        # the last frame at (k0 + frames - 1) / fps: simulate a hair longer so float rounding
        # keeps it
        res = simulate(scene, (k0 + spec["frames"] - 1) / fps + 1e-6, frame_rate=fps,
                       **spec["sim"])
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
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        with contextlib.suppress(OSError):
            tmp.parent.rmdir()
        raise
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


# image encodings a training frame can come from (-> RGB uint8)
_RGB_FROM = {
    "rgb8": None,
    "bgr8": (2, 1, 0),
    "rgba8": None,
    "bgra8": (2, 1, 0),
    "mono8": "grey",
    "8UC3": None,
    "8UC1": "grey",
}


def _rgb8(arr: np.ndarray, encoding: str, where: str) -> np.ndarray:
    if encoding not in _RGB_FROM:
        raise DataError(
            f"{where}: image encoding {encoding!r} is not an 8-bit colour or grey "
            f"image ({', '.join(_RGB_FROM)})"
        )
    how = _RGB_FROM[encoding]
    if how == "grey":
        return np.repeat(arr[..., None], 3, 2)
    arr = arr[..., :3]
    return np.ascontiguousarray(arr[..., list(how)] if how else arr)


def pick_image_topic(reader, topic: str | None = None):
    """The image topic of a bag: ``topic`` if given (must be ``sensor_msgs/msg/Image``), else
    the only Image topic. Raises :class:`DataError` naming the bag's topics otherwise."""
    images = [t for t in reader.topics if t.msgtype == "sensor_msgs/msg/Image"]
    listing = ", ".join(f"{t.name} [{t.msgtype}]" for t in reader.topics) or "none"
    if topic is not None:
        hit = [t for t in reader.topics if t.name == topic]
        if not hit:
            raise DataError(f"{reader.path}: no topic {topic}; topics are: {listing}")
        if hit[0].msgtype != "sensor_msgs/msg/Image":
            raise DataError(
                f"{reader.path}: topic {topic} has type {hit[0].msgtype}, "
                f"not sensor_msgs/msg/Image"
            )
        return hit[0]
    if not images:
        why = getattr(reader, "no_images_reason", None)  # a dataset source says why
        raise DataError(
            f"{reader.path}: no image topic (sensor_msgs/msg/Image) in the bag; training "
            f"needs events and RGB frames from aligned sensors; topics are: {listing}"
            + (f"; {why}" if why else "")
        )
    if len(images) > 1:
        raise DataError(
            f"{reader.path}: several image topics ({', '.join(t.name for t in images)}); "
            f"choose one with --image-topic"
        )
    return images[0]


def import_bag(
    bag,
    scene_dir,
    *,
    event_topic: str | None = None,
    image_topic: str | None = None,
    sensor_map: SensorMap | None = None,
    allow_partial: bool = False,
    log=None,
) -> dict:
    """Decode a recorded bag's event and image topics into a scene cache.

    A damaged bag (a cut-off file, messages that do not deserialise, messages that
    ``metadata.yaml`` lists but the files lack) is refused with what was damaged, unless
    ``allow_partial``: then what is readable is imported, each problem goes to ``log`` as a
    warning and the entry gets ``"partial": true``.

    Frame times are the images' header stamps mapped into the events' sensor time by the
    decoder's time sync (the offset ``header.stamp - sensor time`` of the event packets), so
    stacks and frames line up as they did on the rig.

    Args:
        bag: a bag path (any format ``teto inspect`` reads).
        scene_dir: the scene folder to write (the cache files).
        event_topic: the event topic (default: the only one).
        image_topic: the image topic (default: the only ``sensor_msgs/msg/Image`` topic).
        sensor_map: event -> RGB pixel map; default: same field of view
            (:meth:`SensorMap.from_sizes`, refused when the aspect ratios differ).
        allow_partial: import what a damaged bag holds instead of refusing it.
        log: optional callable receiving the warning lines of a partial import.

    Returns:
        The manifest entry (``name``, ``path``, ``split`` to be set by the caller, counts).
    """
    from teto_ros.commands.events import pick_event_topic
    from teto_ros.commands.partial import warnings_for
    from teto_ros.events.codecs import StreamDecoder
    from teto_ros.contract.errors import ConversionError
    from teto_ros.contract.messages import image_to_array
    from teto_ros.datasets import open_source
    from teto_ros.io.bags import BagError

    where = str(bag)
    with open_source(bag) as reader:
        try:
            ev_info = pick_event_topic(reader, event_topic)
        except BagError as exc:
            raise DataError(str(exc)) from None
        im_info = pick_image_topic(reader, image_topic)
        dec = StreamDecoder()
        chunks, size = [], None
        counts = {ev_info.name: 0, im_info.name: 0}
        for _t, _ty, _tl, msg in reader.messages([ev_info.name], on_error="skip"):
            counts[ev_info.name] += 1
            d = dec.decode_message(msg)
            if d.events.size:
                chunks.append(d.events)
            if dec.width and size is None:
                size = (int(dec.width), int(dec.height))
        if not chunks or size is None:
            raise DataError(f"{where}: topic {ev_info.name} holds no events")
        events = np.concatenate(chunks)
        if np.any(np.diff(events["t"]) < 0):
            events = events[np.argsort(events["t"], kind="stable")]
        frames, stamps, shape = [], [], None
        for _t, _ty, _tl, msg in reader.messages([im_info.name], on_error="skip"):
            counts[im_info.name] += 1
            try:
                arr = image_to_array(msg)
            except ConversionError as exc:
                raise DataError(f"{where}: topic {im_info.name}: {exc}") from None
            rgb = _rgb8(arr, str(msg.encoding), f"{where}: topic {im_info.name}")
            if shape is not None and rgb.shape != shape:
                raise DataError(
                    f"{where}: topic {im_info.name}: image {len(frames)} is "
                    f"{rgb.shape[1]}x{rgb.shape[0]}, the first was {shape[1]}x{shape[0]}"
                )
            shape = rgb.shape
            frames.append(rgb)
            stamps.append(
                int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            )
        if len(frames) < 2:
            raise DataError(
                f"{where}: topic {im_info.name} holds {len(frames)} image(s); need >= 2"
            )
        if not dec.timesync.initialized:
            raise DataError(f"{where}: no event packet gave a time reference")
        times = np.asarray(dec.timesync.to_sensor(np.asarray(stamps, np.int64)), np.int64)
        damage = warnings_for(reader.read_report(counts))
    if damage and not allow_partial:
        raise DataError(f"{where}: damaged: {'; '.join(damage)} (--allow-partial imports what "
                        "is readable)")
    for line in damage:
        if log is not None:
            log(f"warning: {line}")
    order = np.argsort(times, kind="stable")
    times, frames = times[order], np.stack(frames)[order]
    keep = np.r_[True, np.diff(times) > 0]  # duplicate stamps: the first image
    write_scene_cache(
        scene_dir,
        events,
        frames[keep],
        times[keep],
        size,
        sensor_map=sensor_map,
        source={
            "bag": str(Path(bag).resolve()),
            "event_topic": ev_info.name,
            "image_topic": im_info.name,
        },
    )
    name = Path(scene_dir).name
    return {
        "name": name,
        "path": name,
        "n_events": int(events.size),
        "n_frames": int(keep.sum()),
        "width": size[0],
        "height": size[1],
        "source_bag": str(bag),
        **({"partial": True} if damage else {}),
    }


def import_bags(
    bags,
    out,
    *,
    split: str = "train",
    event_topic=None,
    image_topic=None,
    sensor_map=None,
    log=None,
    allow_partial: bool = False,
) -> dict:
    """Import recorded bags as scenes of the corpus ``out`` (created or extended).

    Args:
        bags: bag paths.
        out: corpus folder.
        split: the split of the imported scenes.
        event_topic: see :func:`import_bag`.
        image_topic: see :func:`import_bag`.
        sensor_map: see :func:`import_bag`.
        log: optional callable receiving one line per bag (and the warnings of a partial one).
        allow_partial: see :func:`import_bag`.

    Returns:
        The manifest.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        manifest = load_manifest(out)
    except DataError:
        if (out / "manifest.json").exists():
            raise
        manifest = {"format": CORPUS_FORMAT, "created_by": "teto corpus import", "scenes": []}
    names = {s["name"] for s in manifest["scenes"]}
    for bag in bags:
        base = Path(bag).name.split(".")[0] or "bag"
        name, k = base, 1
        while name in names:
            name, k = f"{base}_{k}", k + 1
        entry = import_bag(
            bag,
            out / name,
            event_topic=event_topic,
            image_topic=image_topic,
            sensor_map=sensor_map,
            allow_partial=allow_partial,
            log=log,
        )
        entry["split"] = split
        manifest["scenes"].append(entry)
        names.add(name)
        save_manifest(out, manifest)
        if log is not None:
            log(f"{bag} -> {name}: {entry['n_events']} events, {entry['n_frames']} frames")
    return manifest


def import_sources(sources, out, *, split: str = "train", log=None) -> dict:
    """Import the bags or dataset sequences (``dataset:LAYOUT:FOLDER``) not yet in the corpus.

    What ``data: {kind: corpus, root: CORPUS, sources: [...]}`` of a training config does
    before training: a source whose name is already a scene's ``source_bag`` is not imported
    again, so a rerun (or a resume) reuses the cache.

    Args:
        sources: bag paths or ``dataset:LAYOUT:FOLDER`` strings.
        out: the corpus folder (created when missing).
        split: the split of newly imported scenes.
        log: optional callable receiving one line per imported source.

    Returns:
        The manifest.
    """
    if isinstance(sources, (str, Path)):
        sources = [sources]
    out = Path(out)
    done: set[str] = set()
    if (out / "manifest.json").exists():
        done = {str(s.get("source_bag")) for s in load_manifest(out)["scenes"]}
    todo = [str(s) for s in sources if str(s) not in done]
    if not todo:
        return load_manifest(out)
    return import_bags(todo, out, split=split, log=log)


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


__all__ = [
    "corpus_summary",
    "import_bag",
    "import_bags",
    "load_manifest",
    "scene_specs",
    "simulate_scene",
    "write_corpus",
]
