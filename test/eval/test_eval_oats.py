"""OATS on a hand-drawn mask and track, and its pieces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from teto_ros.eval.oats import (
    OATS_THRESHOLDS,
    OatsError,
    load_label_pngs,
    mask_distance,
    oats,
    oats_queries,
    sim_label_maps,
)


def _labels():
    lab = np.zeros((3, 10, 10), np.int64)
    lab[0, 2:5, 2:5] = 1   # object 1: x, y in [2, 4]
    lab[1, 2:5, 5:8] = 1   # moved right: x in [5, 7]
    lab[2, 2:5, 5:8] = 1
    return lab


def test_oats_hand_computed():
    tracks = np.array([
        [[3, 3], [3, 3], [0, 0]],          # frame 1: 2 px left of the mask; frame 2 hidden
        [[4, 4], [9.4, 8.6], [6, 3]],      # frame 1: rounds to (9, 9), sqrt(29) from (7, 4)
    ], float)
    vis = np.array([[True, True, False], [True, True, True]])
    r = oats(tracks, vis, _labels(), [1, 1])
    # query 1 over frames {0, 1}: hits [1, 0] for d < 2, [1, 1] from d = 2
    # query 2 over frames {0, 1, 2}: hits [1, 0, 1] below sqrt(29) = 5.39, all from 8
    want = {0: (0.5 + 2 / 3) / 2, 1: (0.5 + 2 / 3) / 2, 2: (1 + 2 / 3) / 2, 4: (1 + 2 / 3) / 2,
            8: 1.0, 16: 1.0}
    for d, v in want.items():
        assert r[f"oats_{d}"] == pytest.approx(v)
    assert r["oats_avg"] == pytest.approx(29 / 36)
    assert r["n_points"] == 5 and r["n_scored_queries"] == 2
    assert r["per_query"]["2"] == pytest.approx([1.0, 2 / 3])


def test_oats_query_frame_empty_mask_and_outside():
    lab = _labels()
    tracks = np.array([[[0, 0], [6, 3], [20, 3]]], float)  # frame 2 outside the image
    vis = np.ones((1, 3), bool)
    r = oats(tracks, vis, lab, [1], query_frames=[1])  # frame 0 is before the query
    assert r["oats_0"] == pytest.approx(0.5) and r["n_points"] == 2
    lab2 = lab.copy()
    lab2[2] = 0  # the object has no mask at frame 2
    tr = np.array([[[0, 0], [6, 3], [6, 3]]], float)
    assert oats(tr, vis, lab2, [1], query_frames=[1])["oats_16"] == pytest.approx(0.5)
    skip = oats(tr, vis, lab2, [1], query_frames=[1], empty_mask="skip")
    assert skip["oats_0"] == 1.0 and skip["n_empty_mask"] == 1
    none = oats(tr, np.zeros((1, 3), bool), lab, [1])
    assert np.isnan(none["oats_avg"]) and none["n_scored_queries"] == 0
    with pytest.raises(OatsError, match="label maps for 3 frames"):
        oats(tr, vis, lab[:2], [1])
    with pytest.raises(OatsError, match="pred_visible shape"):
        oats(tr, vis[:, :2], lab, [1])


def test_distance_test_equals_disk_dilation():
    rng = np.random.default_rng(3)
    m = rng.random((40, 50)) > 0.97
    dist = mask_distance(m)
    for d in OATS_THRESHOLDS:
        yy, xx = np.mgrid[-d:d + 1, -d:d + 1]
        disk = xx * xx + yy * yy <= d * d
        dil = ndimage.binary_dilation(m, structure=disk) if d else m
        assert np.array_equal(dil, dist <= d), d
    assert np.isinf(mask_distance(np.zeros((3, 3), bool))).all()


def test_queries_from_event_mask_and_objects():
    lab = _labels()[0]
    ev = np.zeros((10, 10), bool)
    ev[3, 1:4] = True  # (1, 3) is background, (2, 3), (3, 3) on object 1
    xy, ids = oats_queries(ev, lab)
    assert xy.tolist() == [[2.0, 3.0], [3.0, 3.0]] and ids.tolist() == [1, 1]
    xy1, _ = oats_queries(ev, lab, n=1, seed=0)
    assert xy1.shape == (1, 2)


def test_label_sources(tmp_path):
    import cv2

    for i, lab in enumerate(_labels()):
        cv2.imwrite(str(tmp_path / f"{i:04d}.png"), lab.astype(np.uint16))
    got = load_label_pngs(tmp_path)
    assert len(got) == 3 and np.array_equal(got[1], _labels()[1])
    (tmp_path / "0003.png").write_bytes(b"broken")
    with pytest.raises(OatsError, match="0003.png: not a readable image"):
        load_label_pngs(tmp_path)

    from teto_ros.sim import make_scene, simulate

    res = simulate(make_scene("ego_objects", 64, 48, seed=0), 0.05, render_frames=False)
    maps = sim_label_maps(res.gt, [res.gt.t_start_ns])
    assert maps[0].shape == (48, 64) and maps[0].min() >= 0
    assert np.array_equal(maps[0] > 0, res.gt.layer_map(res.gt.t_start_ns) > 0)


def test_palette_pngs_read_as_object_ids(tmp_path):
    """DAVIS-style / SAM video masks: a palette PNG whose indices are the object ids."""
    from PIL import Image

    for i, lab in enumerate(_labels()):
        im = Image.fromarray(lab.astype(np.uint8), mode="P")
        im.putpalette([0, 0, 0, 255, 0, 0, 0, 255, 0] + [0] * (256 * 3 - 9))
        im.save(tmp_path / f"{i:05d}.png")
    got = load_label_pngs(tmp_path)
    assert len(got) == 3 and all(np.array_equal(g, w) for g, w in zip(got, _labels()))


def test_oats_command_on_an_ergb_sequence_with_label_pngs(tmp_path):
    """teto eval oats --labels DIR --source dataset:bs_ergb:SEQ: queries from the event
    motion mask ∩ the PNG masks at frame 1, the backend run over the sequence, OATS scored."""
    import json

    import cv2
    from support.ergb import write_sim_as_ergb

    from teto_ros.cli import main as cli_main
    from teto_ros.sim import make_scene, simulate

    res = simulate(make_scene("objects_only", width=64, height=48, seed=1), 0.2, frame_rate=50)
    root = write_sim_as_ergb(tmp_path / "seq", "bs_ergb", res)
    masks = tmp_path / "masks"
    masks.mkdir()
    for i, lab in enumerate(sim_label_maps(res.gt, res.frame_times_ns[:6])):
        cv2.imwrite(str(masks / f"{i:05d}.png"), lab.astype(np.uint16))
    out = tmp_path / "res"
    assert cli_main(["eval", "oats", "--out", str(out), "--labels", str(masks), "--source",
                     f"dataset:bs_ergb:{root}", "--queries", "8", "--n-events", "3000"]) == 0
    r = json.loads((out / "oats.json").read_text())["result"]["per_scene"]["masks"]
    assert r["n_queries"] == 8 and r["n_scored_queries"] >= 1
    vals = [r[f"oats_{d}"] for d in OATS_THRESHOLDS]
    assert all(0.0 <= v <= 1.0 for v in vals) and vals == sorted(vals)  # monotone in δ
