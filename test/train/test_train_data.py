"""Training corpus and samples: the corpus command's manifest round trip, samples equal to the
stacks and frames they are made of, stride augmentation, sensor maps, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from support.train import simulate_corpus
from teto_ros.cli import main as teto_main
from teto_ros.events.stack import exp_stack
from teto_ros.events.types import make_events
from teto_ros.train.corpus import scene_specs
from teto_ros.train.data import (
    CorpusDataset,
    DataError,
    SceneCache,
    SensorMap,
    collate_samples,
    load_manifest,
    save_manifest,
    write_scene_cache,
)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus") / "c"
    args = simulate_corpus(out, 3, 64, 48, 10, val=1, fps=(40, 80), seed=5)
    return out, args


def test_corpus_manifest_round_trip(corpus, capsys):
    out, args = corpus
    man = load_manifest(out)
    specs = scene_specs(3, seed=5, width=64, height=48, fps_range=(40, 80), frames=10, n_val=1)
    assert [s["split"] for s in man["scenes"]] == ["train", "train", "val"]
    for entry, spec in zip(man["scenes"], specs):
        assert {k: entry[k] for k in spec} == spec  # every parameter recorded
        c = SceneCache(out / entry["path"])
        assert c.n_frames == entry["n_frames"] == 10
        assert c.info["n_events"] == entry["n_events"] > 0
        assert 40 <= entry["frame_rate"] <= 80
        assert np.allclose(np.diff(c.frame_times_ns), 1e9 / entry["frame_rate"], atol=1)
        # the warm-up: events before the first frame
        assert int(c.count_before(c.frame_times_ns[0])) > 0
        assert (
            c.ground_truth is not None
            and c.ground_truth.frame_times_ns.tolist() == c.frame_times_ns.tolist()
        )
    # scenes differ (seeds, presets, parameters)
    assert len({json.dumps(s["overrides"], sort_keys=True) for s in man["scenes"]}) == 3
    # rerunning keeps the written scenes (resumable) and writes the same manifest
    before = (out / "scene_0000" / "events.npy").stat().st_mtime_ns
    capsys.readouterr()
    assert teto_main(args) == 0
    assert json.loads(capsys.readouterr().out)["scenes"] == 3
    assert (out / "scene_0000" / "events.npy").stat().st_mtime_ns == before
    again = load_manifest(out)
    assert [{k: e[k] for k in spec} for e in again["scenes"]] == specs


def test_corpus_bag_matches_cache(tmp_path):
    from teto_ros.io.bags import open_bag

    out = tmp_path / "c"
    simulate_corpus(out, 1, 40, 32, 4)
    c = SceneCache(out / "scene_0000")
    with open_bag(out / "scene_0000") as bag:
        names = {t.name for t in bag.topics}
    assert {"/event_camera/events", "/camera/image_raw"} <= names
    assert c.ground_truth.extra["n_events"] == c.info["n_events"]


def test_sample_is_stacks_and_frames_at_rgb_times(corpus):
    out, _ = corpus
    ds = CorpusDataset(out, T=4, stride_max=2, crop_hw=(32, 40), n_events=500, bins=5, seed=1)
    assert len(ds) > 0 and all(ds.scene_entries[si]["split"] == "train" for si, _, _ in ds.items)
    s = ds[len(ds) // 2]
    c = ds.cache(s.meta["scene_index"])
    x0, y0, w, h = s.meta["crop"]
    idx = np.array(s.meta["frame_indices"])
    assert (np.diff(idx) == s.meta["stride"]).all() and idx[0] == s.meta["start"]
    assert s.times_ns.tolist() == c.frame_times_ns[idx].tolist()
    assert s.rgb.shape == (4, 3, 32, 40) and s.stacks.shape == (4, 5, 32, 40)
    ev = np.asarray(c.events)
    for k, t in enumerate(s.times_ns.tolist()):
        ref = exp_stack(ev[ev["t"] <= t], 64, 48, n=500, bins=5)[
            y0 : y0 + h, x0 : x0 + w
        ].transpose(2, 0, 1)
        assert torch.equal(s.stacks[k], torch.from_numpy(np.ascontiguousarray(ref)))
        assert torch.equal(
            s.rgb[k],
            torch.from_numpy(np.array(c.frames[idx[k], y0 : y0 + h, x0 : x0 + w]))
            .permute(2, 0, 1)
            .float(),
        )
    assert s.object_mask is None and s.gt["ground_truth"] is c.ground_truth
    assert s.meta["rgb_crop"] == [x0, y0, w, h]  # shared sensor: identity
    # deterministic per (seed, epoch, item); another epoch draws other crops / strides
    assert ds[3].meta == ds[3].meta
    draws = set()
    for e in range(6):
        ds.set_epoch(e)
        draws.add((tuple(ds[3].meta["crop"]), ds[3].meta["stride"]))
    assert len(draws) > 1
    assert {ds[i].meta["stride"] for i in range(len(ds))} <= {1, 2}


def test_stride_augmentation_uniform(corpus):
    out, _ = corpus
    ds = CorpusDataset(out, T=2, stride_max=3, crop_hw=(16, 16), n_events=10, bins=2, min_events=0)
    first = [
        i for i, (si, st, _) in enumerate(ds.items) if st == 0
    ]  # all 3 strides fit at start 0
    counts = np.zeros(4)
    for e in range(200):
        ds.set_epoch(e)
        for i in first:
            counts[ds[i].meta["stride"]] += 1
    frac = counts[1:] / counts.sum()
    assert np.allclose(frac, 1 / 3, atol=0.06)


def test_collate_and_masks(corpus):
    out, _ = corpus
    ds = CorpusDataset(out, T=3, crop_hw=(16, 24), n_events=200, bins=4)
    a, b = ds[0], ds[1]
    batch = collate_samples([a, b])
    assert batch["stacks"].shape == (2, 3, 4, 16, 24) and batch["rgb"].shape == (2, 3, 3, 16, 24)
    assert batch["times_ns"].dtype == torch.int64 and batch["object_mask"] is None
    b.object_mask = torch.ones(16, 24, dtype=torch.bool)
    batch = collate_samples([a, b])
    assert batch["has_mask"].tolist() == [False, True]
    assert batch["object_mask"][0].sum() == 0 and batch["object_mask"][1].all()
    with pytest.raises(DataError, match="different shapes"):
        collate_samples([a, CorpusDataset(out, T=3, crop_hw=(16, 16), n_events=200, bins=4)[0]])


def test_sensor_map_between_resolutions(tmp_path):
    # RGB at twice the event resolution: the RGB crop is resampled onto the event crop's grid
    ev = make_events([1, 2], [1, 2], [1, 0], [10, 20])
    yy, xx = np.mgrid[0:40, 0:64]
    frame = np.stack([xx * 3, yy * 5, np.zeros_like(xx)], -1).astype(np.uint8)  # linear ramps
    write_scene_cache(tmp_path / "s", ev, np.stack([frame, frame]), [15, 25], (32, 20))
    c = SceneCache(tmp_path / "s")
    m = c.sensor_map
    assert (m.sx, m.sy, m.ox, m.oy) == (2.0, 2.0, 0.5, 0.5)  # pixel centres: x_rgb = 2 x_ev + 0.5
    assert m.crop_to_rgb((4, 2, 8, 6)) == (8.0, 4.0, 16.0, 12.0)
    crop = c.rgb_crop([0], (4, 2, 8, 6))[0]
    # the ramps sampled at event pixel centres (x_rgb = 2 x + 0.5 between two RGB pixels)
    ex = np.arange(4, 12) * 2 + 0.5
    assert np.abs(crop[0, :, 0].astype(float) - 3 * ex).max() <= 1.0
    with pytest.raises(DataError, match="aspect ratios"):
        SensorMap.from_sizes((32, 20), (64, 64))


def test_refusals(tmp_path, corpus, capsys):
    out, _ = corpus
    with pytest.raises(DataError, match="no corpus manifest"):
        CorpusDataset(tmp_path)
    with pytest.raises(DataError, match="smaller than crop_hw"):
        CorpusDataset(out, crop_hw=(96, 128))
    with pytest.raises(DataError, match="no scenes in split 'test'"):
        CorpusDataset(out, crop_hw=(16, 16), split="test")
    with pytest.raises(DataError, match="no sample fits"):
        CorpusDataset(out, T=40, crop_hw=(16, 16), n_events=10)
    with pytest.raises(DataError, match="no events"):
        write_scene_cache(
            tmp_path / "e",
            make_events([], [], [], []),
            np.zeros((2, 4, 4, 3), np.uint8),
            [1, 2],
            (4, 4),
        )
    with pytest.raises(DataError, match="outside the 4x4"):
        write_scene_cache(
            tmp_path / "e",
            make_events([5], [0], [1], [0]),
            np.zeros((2, 4, 4, 3), np.uint8),
            [1, 2],
            (4, 4),
        )
    bad = tmp_path / "bad"
    bad.mkdir()
    save_manifest(
        bad, {"format": "teto_ros.train.corpus/1", "scenes": [{"name": "a", "split": "train"}]}
    )
    with pytest.raises(DataError, match=r"scenes\[0\] lacks key 'path'"):
        load_manifest(bad)
    (bad / "x").write_text("x")
    assert teto_main(["simulate", "--corpus", "2", "--out", str(bad / "x")]) == 1
    assert "not a directory" in capsys.readouterr().err
    assert (
        teto_main(["simulate", "--corpus", "2", "--val", "3", "--out", str(tmp_path / "n")]) == 1
    )
    assert "--val must be in 0..2" in capsys.readouterr().err


def test_bench_data_json(corpus, capsys):
    out, _ = corpus
    args = [
        "bench",
        "data",
        "--json",
        "--corpus",
        str(out),
        "--frames",
        "3",
        "--crop",
        "16",
        "24",
        "--n-events",
        "100",
        "--bins",
        "3",
        "--samples",
        "2",
        "--teachers",
        "oracle",
    ]
    assert teto_main(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["target"] == "data" and rep["items"] > 0 and rep["sample"]["n"] == 2
    assert rep["sample"]["median_ms"] > 0 and set(rep["teachers"]) == {"oracle"}
    assert rep["config"]["crop_hw"] == [16, 24] and "loadavg_1min_at_start" in rep["host"]


def test_dataset_pickles_without_the_arrays(corpus):
    import pickle

    out, _ = corpus
    ds = CorpusDataset(out, T=3, crop_hw=(16, 24), n_events=200, bins=4)
    a = ds[2]
    blob = pickle.dumps(ds)
    assert len(blob) < 20_000  # no event or frame arrays inside
    b = pickle.loads(blob)[2]
    assert torch.equal(a.stacks, b.stacks) and torch.equal(a.rgb, b.rgb) and a.meta == b.meta
