"""DSEC, EVIMO2 (+ ETAP tracks) and EDS/EC readers on files in the exact layouts, written here."""

from __future__ import annotations

import cv2
import h5py
import hdf5plugin
import numpy as np
import pytest

from teto_ros.datasets.dsec import (
    DsecError,
    DsecEvents,
    DsecFlowSequence,
    read_flow_png,
    read_flow_timestamps,
    write_flow_png,
    write_submission,
)
from teto_ros.datasets.eds import EdsError, FeatureTrackSequence, read_tracks_txt, write_tracks_txt
from teto_ros.datasets.evimo2 import Evimo2Error, open_evimo2
from support.dsec import write_dsec_events
from support.evimo2 import write_evimo2
from teto_ros.events.codecs import StreamDecoder


def test_flow_png_codec_hand_coded_and_round_trip(tmp_path):
    code = np.zeros((2, 3, 3), np.uint16)  # RGB
    code[..., 0] = 2**15 + 192  # x = 1.5 px
    code[..., 1] = 2**15 - 128  # y = -1 px
    code[..., 2] = [[1, 0, 1], [1, 1, 1]]
    cv2.imwrite(str(tmp_path / "hand.png"), code[..., ::-1])  # OpenCV writes BGR
    flow, valid = read_flow_png(tmp_path / "hand.png")
    assert flow.dtype == np.float32 and flow.shape == (2, 3, 2)
    assert np.all(flow[..., 0] == 1.5) and np.all(flow[..., 1] == -1.0)
    assert valid.tolist() == [[True, False, True], [True, True, True]]
    rng = np.random.default_rng(0)
    f = np.rint(rng.uniform(-200, 200, (5, 7, 2)) * 128) / 128  # representable values
    v = rng.random((5, 7)) > 0.3
    write_flow_png(tmp_path / "rt.png", f, v)
    f2, v2 = read_flow_png(tmp_path / "rt.png")
    assert np.array_equal(f2, f.astype(np.float32)) and np.array_equal(v2, v)
    with pytest.raises(DsecError, match=r"submission flow is \(5, 7\), DSEC's checker wants"):
        write_submission(tmp_path / "sub", "interlaken_00_b", 12, f)
    sub = write_submission(tmp_path / "sub", "interlaken_00_b", 12, f, expected_hw=None)
    assert sub == tmp_path / "sub" / "interlaken_00_b" / "000012.png"
    f3, v3 = read_flow_png(sub)
    assert np.array_equal(f3, f.astype(np.float32)) and not v3.any()
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n garbage")
    with pytest.raises(DsecError, match="bad.png: not a readable PNG"):
        read_flow_png(tmp_path / "bad.png")
    cv2.imwrite(str(tmp_path / "u8.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(DsecError, match="16-bit with 3 channels"):
        read_flow_png(tmp_path / "u8.png")


def test_flow_timestamps(tmp_path):
    (tmp_path / "forward_timestamps.txt").write_text(
        "# from_timestamp_us, to_timestamp_us\n1000, 101000\n101000, 201000\n")
    assert read_flow_timestamps(tmp_path / "forward_timestamps.txt").tolist() == [
        [1000, 101000], [101000, 201000]]
    (tmp_path / "t.csv").write_text("from_timestamp_us, to_timestamp_us, file_index\n5, 9, 820\n")
    assert read_flow_timestamps(tmp_path / "t.csv").tolist() == [[5, 9, 820]]
    (tmp_path / "x.txt").write_text("1, 2\n3, x\n")
    with pytest.raises(DsecError, match="x.txt:2"):
        read_flow_timestamps(tmp_path / "x.txt")


def test_dsec_events_windows_rectify_and_flow_sequence(tmp_path):
    seq = tmp_path / "zurich_city_00_a"
    (seq / "events" / "left").mkdir(parents=True)
    (seq / "flow" / "forward").mkdir(parents=True)
    rng = np.random.default_rng(1)
    n = 5000
    t = np.sort(rng.integers(0, 250_000, n))
    x, y, p = rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n)
    write_dsec_events(seq / "events" / "left" / "events.h5", x, y, t, p, 7_000_000)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    with h5py.File(seq / "events" / "left" / "rectify_map.h5", "w") as f:
        f.create_dataset("rectify_map", data=np.stack([xx + 1.2, yy - 0.4], -1))
    (seq / "flow" / "forward_timestamps.txt").write_text(
        "# from_timestamp_us, to_timestamp_us\n7000000, 7100000\n7100000, 7200000\n")
    for i in range(2):
        write_flow_png(seq / "flow" / "forward" / f"{i:06d}.png", np.full((480, 640, 2), i, float))

    with DsecEvents(seq / "events" / "left" / "events.h5") as ev:
        assert ev.n_events == n and ev.t_first_us == 7_000_000 + t[0]
        for a, b in ((7_000_000, 7_100_000), (7_012_345, 7_012_346), (7_249_000, 7_900_000)):
            got = ev.events_between(a, b)
            sel = (t + 7_000_000 >= a) & (t + 7_000_000 < b)
            assert np.array_equal(got["x"], x[sel]) and np.array_equal(got["t"],
                                                                       (t[sel] + 7_000_000) * 1000)
        chunks = list(ev.iter_chunks(chunk=1500))
        assert [c.shape[0] for c in chunks] == [1500, 1500, 1500, 500]
        dec = StreamDecoder(strict=True)
        msgs = [m for _, _, _, m in ev.as_source().messages()]
        assert np.array_equal(np.concatenate([dec.decode_message(m).events for m in msgs]),
                              np.concatenate(chunks))
    from teto_ros.datasets import open_source

    with open_source(f"dataset:dsec_rect:{seq}") as src:  # the flow ground truth's frame
        got = np.concatenate([dec.decode_message(m).events for _, _, _, m in src.messages()])
    with DsecEvents(seq / "events" / "left" / "events.h5",
                    seq / "events" / "left" / "rectify_map.h5") as ev:
        want = np.concatenate([ev.rectify(c) for c in ev.iter_chunks()])
    assert got.shape[0] < n and np.array_equal(got, want)
    with DsecFlowSequence(seq) as s:
        assert len(s) == 2 and s.window_us(1) == (7_100_000, 7_200_000)
        f1, v1 = s.flow(1)
        assert f1.shape == (480, 640, 2) and np.all(f1 == 1) and v1.all()
        e = s.events_for(0)
        sel = t < 100_000
        xr, yr = np.rint(x[sel] + 1.2), np.rint(y[sel] - 0.4)
        keep = (xr < 640) & (yr >= 0)
        assert np.array_equal(e["x"], xr[keep]) and np.array_equal(e["y"], yr[keep])


def test_dsec_corrupted_files(tmp_path):
    (tmp_path / "events.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(DsecError, match="events.h5: not a readable HDF5"):
        DsecEvents(tmp_path / "events.h5")
    with h5py.File(tmp_path / "e2.h5", "w") as f:
        f.create_dataset("events/x", data=np.zeros(3, np.uint16))
    with pytest.raises(DsecError, match=r"e2.h5: no /events/y"):
        DsecEvents(tmp_path / "e2.h5")


def test_evimo2_events_and_etap_tracks(tmp_path):
    t, xy = write_evimo2(tmp_path / "scene13_dyn_test_00_000000")
    seq = open_evimo2(tmp_path / "scene13_dyn_test_00_000000")
    assert (seq.width, seq.height, len(seq)) == (640, 480, 1000)
    e = seq.events_between(10_200_000_000, 10_400_000_000)
    sel = (t >= 10.2) & (t < 10.4)
    assert np.array_equal(e["x"], xy[sel, 0]) and np.array_equal(e["y"], xy[sel, 1])
    tr = seq.tracks
    assert tr.times_ns.tolist() == [10_000_000_000, 10_500_000_000, 11_000_000_000]
    assert tr.tracks.shape == (2, 3, 2) and tr.tracks[1, 2].tolist() == [7, 5]
    assert tr.visible.tolist() == [[True, True, False], [False, True, True]]
    assert tr.query_frames.tolist() == [0, 1]  # first visible frame
    assert tr.queries_xy.tolist() == [[1, 2], [6, 5]]
    (tmp_path / "scene13_dyn_test_00_000000" / "dataset_events_t.npy").write_bytes(b"junk")
    with pytest.raises(Evimo2Error, match="dataset_events_t.npy: not a readable .npy"):
        open_evimo2(tmp_path / "scene13_dyn_test_00_000000")


def test_eds_txt_and_h5_events_and_tracks(tmp_path):
    ec = tmp_path / "shapes_6dof"
    ec.mkdir()
    (ec / "events.txt").write_text("0.000100 5 6 1\n0.000200 7 8 0\n0.001500 1 2 1\n")
    write_tracks_txt(ec / "shapes_6dof.gt.txt", [[0, 0.0, 1.0, 2.0], [0, 0.1, 1.5, 2.0],
                                                 [1, 0.0, 9.0, 9.0]])
    s = FeatureTrackSequence(ec, 240, 180)
    ev = np.concatenate(list(s.iter_chunks(chunk=2)))
    assert ev["t"].tolist() == [100_000, 200_000, 1_500_000] and ev["x"].tolist() == [5, 7, 1]
    assert s.events_between(150_000, 2_000_000)["y"].tolist() == [8, 2]
    assert s.gt_tracks()[:, 0].tolist() == [0, 0, 1]
    eds = tmp_path / "00_peanuts_dark"
    eds.mkdir()
    with h5py.File(eds / "events.h5", "w") as f:
        for k, v in (("x", [1, 2]), ("y", [3, 4]), ("t", [10, 20]), ("p", [1, 0])):
            f.create_dataset(f"events/{k}", data=np.array(v), **hdf5plugin.Blosc())
    e2 = FeatureTrackSequence(eds, 640, 480).events_between(0, 10**9)
    assert e2["t"].tolist() == [10_000, 20_000] and e2["polarity"].tolist() == [1, 0]
    (ec / "events.txt").write_text("0.1 1 2 1\n0.2 x 3 0\n")
    with pytest.raises(EdsError, match="events.txt: lines 1-2"):
        list(FeatureTrackSequence(ec, 240, 180).iter_chunks())
    (ec / "bad.gt.txt").write_text("1 2 3\n")
    with pytest.raises(EdsError, match="3 columns"):
        read_tracks_txt(ec / "bad.gt.txt")


def test_open_source_detects_and_names_layouts(tmp_path):
    from teto_ros.datasets import detect_layout, open_source

    write_evimo2(tmp_path / "ev", with_tracks=False)
    assert detect_layout(tmp_path / "ev") == "evimo2"
    with open_source(tmp_path / "ev") as src:
        n = sum(m.events.shape[0] // 8 for _, _, _, m in src.messages())
    assert n == 1000  # mono: 8 bytes per event
    ec = tmp_path / "ec"
    ec.mkdir()
    (ec / "events.txt").write_text("0.0001 5 6 1\n")
    assert detect_layout(ec) is None
    with open_source(f"dataset:ec:{ec}") as src:
        assert src.width == 240 and len(list(src.messages())) == 1
    from teto_ros.datasets import DatasetError

    with pytest.raises(DatasetError, match="unknown dataset layout 'nope'"):
        open_source(f"dataset:nope:{ec}")


def test_eds_h5_top_level_keys_and_corrected_events(tmp_path):
    """EDS's events.h5 holds x, y, t, p at the top level (as the EDS release and the benchmark
    loaders read it); events_corrected.* (the undistorted events the ground truth is in) wins."""
    seq = tmp_path / "01_peanuts_light"
    seq.mkdir()
    with h5py.File(seq / "events.h5", "w") as f:
        for k, v in (("x", [1, 2, 3]), ("y", [3, 4, 5]), ("t", [10, 20, 30]), ("p", [1, 0, 1])):
            f.create_dataset(k, data=np.array(v), **hdf5plugin.Blosc())
    s = FeatureTrackSequence(seq, 640, 480)
    e = s.events_between(0, 10**9)
    assert s.events_path.name == "events.h5"
    assert e["x"].tolist() == [1, 2, 3] and e["t"].tolist() == [10_000, 20_000, 30_000]
    with h5py.File(seq / "events_corrected.h5", "w") as f:
        for k, v in (("x", [7]), ("y", [8]), ("t", [15]), ("p", [0])):
            f.create_dataset(k, data=np.array(v))
    s2 = FeatureTrackSequence(seq, 640, 480)
    assert s2.events_path.name == "events_corrected.h5"
    assert s2.events_between(0, 10**9)["x"].tolist() == [7]
    with h5py.File(seq / "events_corrected.h5", "w") as f:
        f.create_dataset("x", data=np.zeros(2))
        f.create_dataset("t", data=np.zeros(2))
    with pytest.raises(EdsError, match=r"events_corrected.h5: no datasets y, p"):
        list(FeatureTrackSequence(seq, 640, 480).iter_chunks())


def test_evimo2_etap_windows_and_never_projected_points(tmp_path):
    from teto_ros.datasets.evimo2 import Evimo2Tracks, read_etap_samples

    root = tmp_path / "scene15_dyn_test_05_000000"
    write_evimo2(root, with_tracks=False)
    nan = np.nan
    with h5py.File(root / "dataset_tracks.h5", "w") as f:  # ETAP's writer: float32, NaN unseen
        f["times"] = np.array([0.6, 0.7, 0.8, 0.9], np.float32)
        f["tracks"] = np.array([[[1, 1], [nan, nan]], [[2, 1], [5, 5]], [[3, 1], [6, 5]],
                                [[4, 1], [7, 5]]], np.float32)
        f["occlusions"] = np.array([[0, 1], [1, 0], [0, 0], [0, 0]], bool)
    tr = Evimo2Tracks(root / "dataset_tracks.h5", window_s=(0.7, 0.9))
    assert tr.times_ns.shape == (3,) and tr.visible.tolist() == [[False, True, True],
                                                                 [True, True, True]]
    assert tr.query_frames.tolist() == [1, 0]  # first visible frame inside the window
    full = open_evimo2(root).tracks
    assert full.query_frames.tolist() == [0, 1] and np.isnan(full.tracks[1, 0]).all()
    from teto_ros.eval.tap import tap_metrics

    m = tap_metrics(full.query_frames, full.tracks, full.visible, np.nan_to_num(full.tracks),
                    full.visible)
    assert m["delta_avg"] == 1.0 and m["oa"] == 1.0  # the NaN entry is occluded, not scored
    with pytest.raises(Evimo2Error, match=r"no frame time in the window \[2.0, 3.0\]"):
        Evimo2Tracks(root / "dataset_tracks.h5", window_s=(2.0, 3.0))
    csv = tmp_path / "val_samples.csv"
    csv.write_text("name,t_start,t_end\nsamsung_mono/imo/eval/scene15_dyn_test_05_000000,0.7,1.4\n")
    assert read_etap_samples(csv) == [("samsung_mono/imo/eval/scene15_dyn_test_05_000000",
                                       0.7, 1.4)]
    csv.write_text("name,t_start,t_end\nscene,0.7\n")
    with pytest.raises(Evimo2Error, match=r"val_samples.csv:2: expected 'name,t_start,t_end'"):
        read_etap_samples(csv)


def test_evimo2_samsung_polarity_inverted_and_column_arrays(tmp_path):
    """EVIMO2's docs: Samsung polarity is inverted compared to Prophesee; t and p may be
    (N, 1) columns."""
    root = tmp_path / "samsung_mono" / "imo" / "eval" / "scene13_dyn_test_00_000000"
    root.parent.mkdir(parents=True)
    write_evimo2(root, with_tracks=False)
    p = np.load(root / "dataset_events_p.npy")
    np.save(root / "dataset_events_p.npy", p[:, None])
    np.save(root / "dataset_events_t.npy", np.load(root / "dataset_events_t.npy")[:, None])
    sam = open_evimo2(root)
    assert sam.invert_polarity and len(sam) == 1000
    e = sam.events_between(0, 20 * 10**9)
    assert np.array_equal(e["polarity"], p == 0)
    assert np.array_equal(open_evimo2(root, invert_polarity=False).events_between(
        0, 20 * 10**9)["polarity"], p > 0)
    write_evimo2(tmp_path / "flea3_7_seq", with_tracks=False)
    assert not open_evimo2(tmp_path / "flea3_7_seq").invert_polarity


def test_corrupted_etap_tracks_and_eds_events(tmp_path):
    """Junk where an h5 file should be: one clear line naming the file, for ETAP's tracks and
    EDS's events (the DSEC, EVIMO2 npy and ERGB cases are above and in test_ergb.py)."""
    from teto_ros.datasets.evimo2 import Evimo2Tracks

    (tmp_path / "dataset_tracks.h5").write_bytes(b"\x89HDF\r\n truncated")
    with pytest.raises(Evimo2Error, match="dataset_tracks.h5: not a readable HDF5 file"):
        Evimo2Tracks(tmp_path / "dataset_tracks.h5")
    with h5py.File(tmp_path / "short.h5", "w") as f:  # ETAP's keys, mismatched shapes
        f["times"] = np.zeros(3)
        f["tracks"] = np.zeros((2, 4, 2))
        f["occlusions"] = np.zeros((2, 4), bool)
    with pytest.raises(Evimo2Error, match=r"/tracks is \(2, 4, 2\), expected \(3, N, 2\)"):
        Evimo2Tracks(tmp_path / "short.h5")
    eds = tmp_path / "03_rocket_earth_dark"
    eds.mkdir()
    (eds / "events.h5").write_bytes(b"not an h5 file")
    with pytest.raises(EdsError, match="events.h5: not a readable HDF5 file"):
        list(FeatureTrackSequence(eds, 640, 480).iter_chunks())
