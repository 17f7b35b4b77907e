"""``teto corpus import``: a recorded (here: simulated) bag decoded into a scene cache that
equals the simulator's own arrays; refusals of bags that cannot train."""

from __future__ import annotations

import json

import numpy as np
import pytest

from teto_ros.cli import main as teto_main
from teto_ros.sim import make_scene, simulate
from teto_ros.sim.record import write_sim_bag
from teto_ros.train.corpus import import_bag
from teto_ros.train.data import CorpusDataset, DataError, SceneCache, SensorMap, load_manifest


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    res = simulate(make_scene("ego_objects", width=48, height=32, seed=1), 0.2, frame_rate=50)
    write_sim_bag(res, d / "rig")
    return d, res


def test_import_round_trip(sim, tmp_path, capsys):
    d, res = sim
    out = tmp_path / "corpus"
    assert teto_main(["corpus", "import", str(d / "rig"), str(d / "rig"), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scenes"] == 2 and summary["train"] == 2
    man = load_manifest(out)
    assert [s["name"] for s in man["scenes"]] == ["rig", "rig_1"]
    c = SceneCache(out / "rig")
    assert np.array_equal(np.asarray(c.events), res.events)  # decoded evt3 = simulated events
    assert np.array_equal(np.asarray(c.frames), res.frames)
    assert c.frame_times_ns.tolist() == res.frame_times_ns.tolist()  # stamps -> sensor time
    assert c.sensor_map.is_identity and c.info["source"]["image_topic"] == "/camera/image_raw"
    ds = CorpusDataset(out, T=3, crop_hw=(16, 16), n_events=100, bins=3)
    assert len(ds) > 0 and ds[0].gt is None  # recorded scenes carry no ground truth


def test_import_refusals(sim, tmp_path):
    d, res = sim
    write_sim_bag(res, d / "events_only", images=False)
    with pytest.raises(DataError, match="no image topic"):
        import_bag(d / "events_only", tmp_path / "a")
    with pytest.raises(DataError, match="no topic /nope"):
        import_bag(d / "rig", tmp_path / "a", image_topic="/nope")
    with pytest.raises(DataError, match="not sensor_msgs/msg/Image"):
        import_bag(d / "rig", tmp_path / "a", image_topic="/event_camera/events")
    from teto_ros.io.bags import BagWriter
    from teto_ros.io.msgs import image

    with BagWriter(d / "images_only") as bw:
        bw.add_topic("/camera/image_raw", "sensor_msgs/msg/Image")
        for k in range(3):
            bw.write("/camera/image_raw", k, image(res.frames[k], "rgb8", stamp_ns=k))
    with pytest.raises(DataError, match="no event topic"):
        import_bag(d / "images_only", tmp_path / "b")
    # an explicit map is kept; mismatched aspect ratios without one are refused
    import_bag(d / "rig", tmp_path / "m", sensor_map=SensorMap(1.0, 1.0, 0.0, 0.0))
    assert SceneCache(tmp_path / "m").sensor_map.is_identity
    # RGB of another aspect ratio than the events without an explicit map: refused
    from teto_ros.train.data import write_scene_cache

    with pytest.raises(DataError, match="different aspect ratios"):
        write_scene_cache(
            tmp_path / "c", res.events, np.zeros((2, 64, 48, 3), np.uint8), [1, 2], (48, 32)
        )


def test_import_of_a_dataset_sequence(tmp_path, capsys):
    """A BS-ERGB sequence (the layout written here) imports like a bag: the same events and
    frames as the simulator result it was written from."""
    from support.ergb import write_sim_as_ergb

    res = simulate(make_scene("ego_objects", width=48, height=32, seed=2), 0.2, frame_rate=50)
    root = write_sim_as_ergb(tmp_path / "seq", "bs_ergb", res)
    out = tmp_path / "corpus"
    assert teto_main(["corpus", "import", f"dataset:bs_ergb:{root}", "--out", str(out)]) == 0
    c = SceneCache(out / "seq")
    lo, hi = np.searchsorted(res.events["t"], res.frame_times_ns[[0, -1]])
    want = res.events[lo:hi]  # BS-ERGB holds the events between the first and last frame
    got = np.asarray(c.events)
    assert got.size == want.size and np.array_equal(got["x"], want["x"])
    assert np.array_equal(got["t"] // 1000, want["t"] // 1000)  # the layout stores µs
    assert np.array_equal(np.asarray(c.frames), res.frames)


def test_train_config_names_dataset_sources(tmp_path):
    """``data: {kind: corpus, root, sources: [dataset:LAYOUT:FOLDER, ...]}``: teto train
    imports the sources into the corpus first (once: a rerun reuses the scene)."""
    from support.ergb import write_sim_as_ergb

    from teto_ros.train.config import ConfigError
    from teto_ros.train.trainer import build_dataset

    res = simulate(make_scene("ego_objects", width=48, height=32, seed=2), 0.2, frame_rate=50)
    root = write_sim_as_ergb(tmp_path / "seq", "hs_ergb", res)
    corpus = tmp_path / "corpus"
    sec = {"kind": "corpus", "root": str(corpus), "sources": [f"dataset:hs_ergb:{root}"],
           "T": 4, "crop_hw": [32, 48], "min_events": 1}
    ds, _ = build_dataset(dict(sec))
    man = json.loads((corpus / "manifest.json").read_text())
    assert [s["name"] for s in man["scenes"]] == ["seq"] and len(ds) > 0
    assert man["scenes"][0]["source_bag"] == f"dataset:hs_ergb:{root}"
    build_dataset(dict(sec))  # again: nothing new is imported
    assert len(json.loads((corpus / "manifest.json").read_text())["scenes"]) == 1
    with pytest.raises(ConfigError, match="data.sources needs data.root"):
        build_dataset({"kind": "corpus", "sources": [f"dataset:hs_ergb:{root}"]})


def test_a_damaged_bag_is_refused_or_imported_partially(tmp_path, capsys, repo_root):
    """Issue 10 ('truncated or damaged inputs'): the sample bag cut 1000 bytes into its second
    chunk gave a scene of what was read, silently. Now it is refused naming the damage;
    --allow-partial imports the readable part with a warning and marks the scene partial."""
    import shutil

    from teto_ros.io.bags import open_bag

    src = repo_root / "bags" / "sample"
    cut = tmp_path / "cut"
    cut.mkdir()
    shutil.copy(src / "metadata.yaml", cut)
    with open_bag(src) as r:
        first = r._sources[0]._reader.get_summary().chunk_indexes[1].chunk_start_offset
    (cut / "sample_0.mcap").write_bytes((src / "sample_0.mcap").read_bytes()[:first + 1000])
    out = tmp_path / "corpus"
    assert teto_main(["corpus", "import", str(cut), "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "damaged:" in err and "--allow-partial" in err and "Traceback" not in err
    assert not (out / "cut").exists()
    assert teto_main(["corpus", "import", str(cut), "--out", str(out), "--allow-partial"]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err
    (scene,) = load_manifest(out)["scenes"]
    assert scene["partial"] is True and scene["n_events"] > 0
