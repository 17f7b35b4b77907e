"""Frames of the DSEC and EDS/EC layouts (files written here), and the refusals where a data
set has none (raw DSEC events, EVIMO2's event cameras)."""

from __future__ import annotations

import math

import cv2
import h5py
import numpy as np
import pytest

from support.dsec import (
    K_RECT0,
    scaled_k_rect1,
    write_calibration,
    write_dsec_events,
    write_frames,
)
from teto_ros.contract.messages import image_to_array
from teto_ros.datasets import open_source
from teto_ros.datasets.dsec import DsecError, DsecFrames, event_frame_homography
from teto_ros.datasets.eds import EdsError, FeatureTrackSequence
from teto_ros.datasets.source import IMAGE_TOPIC


def _apply(h, u, v):
    q = h @ np.array([u, v, 1.0])
    return q[:2] / q[2]


def _ry(theta):
    c, s = math.cos(theta), math.sin(theta)
    return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]


def test_dsec_homography_hand_computed(tmp_path):
    """camRect0 -> camRect1 at infinite depth: K_r1 R_rect1 R_10 R_rect0^T K_r0^-1."""
    k1 = [1000.0, 1000.0, 719.5, 539.5]
    theta = math.atan(0.1)
    # T_10 rotates camera-0 points into camera 1 (its translation is ignored: infinite depth)
    t10 = np.eye(4)
    t10[:3, :3] = _ry(theta)
    t10[:3, 3] = [0.3, -0.2, 0.1]
    h = event_frame_homography(write_calibration(tmp_path / "a", k1, t_10=t10.tolist()))
    # the optical axis of camRect0, [0, 0, 1], is [sin, 0, cos] in camera 1: u1 = cx + fx tan
    assert np.allclose(_apply(h, 319.5, 239.5), [719.5 + 100.0, 539.5])
    # no rotation: u1 = (fx1 / fx0) (u0 - cx0) + cx1
    h0 = event_frame_homography(write_calibration(tmp_path / "b", k1))
    assert np.allclose(_apply(h0, 100.0, 50.0), [2 * (100 - 319.5) + 719.5,
                                                 2 * (50 - 239.5) + 539.5])
    # R_rect0 enters transposed: the camRect0 axis is R_rect0^T [0,0,1] = [-sin, 0, cos]
    h2 = event_frame_homography(write_calibration(tmp_path / "c", k1, r_rect0=_ry(theta)))
    assert np.allclose(_apply(h2, 319.5, 239.5), [719.5 - 100.0, 539.5])
    bad = write_calibration(tmp_path / "d", k1)
    bad.write_text(bad.read_text().replace("T_10", "T_01"))
    with pytest.raises(DsecError, match="cam_to_cam.yaml: no extrinsics/T_10"):
        event_frame_homography(bad)


def _dsec_seq(tmp_path, n_frames=3):
    seq = tmp_path / "zurich_city_04_a"
    left = seq / "events" / "left"
    left.mkdir(parents=True)
    write_dsec_events(left / "events.h5", [10, 20, 30], [5, 6, 7], [0, 40_000, 90_000],
                      [1, 0, 1], 1_000_000)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    with h5py.File(left / "rectify_map.h5", "w") as f:
        f.create_dataset("rectify_map", data=np.stack([xx, yy], -1))
    frames = []
    for i in range(n_frames):
        img = np.zeros((1080, 1440, 3), np.uint8)
        img[..., 2] = 200  # B
        img[400:440, 600:640, 0] = 250  # a red square in camRect1 pixels
        img[0, 0, 1] = i  # frames differ
        frames.append(img)
    write_frames(seq, frames, [1_000_000 + 50_000 * i for i in range(n_frames)])
    write_calibration(seq, [1000.0, 1000.0, 719.5, 539.5])
    return seq


def test_dsec_frames_on_the_event_grid(tmp_path):
    seq = _dsec_seq(tmp_path)
    fr = DsecFrames(seq)
    assert len(fr) == 3 and fr.frame_size == (1440, 1080)
    assert fr.times_ns.tolist() == [1_000_000_000, 1_050_000_000, 1_100_000_000]
    img = fr.image(1)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    # u1 = 2 u0 + 80.5, v1 = 2 v0 + 60.5: the square [600, 640) x [400, 440) of the frame is
    # event pixels u0 in (259.75, 279.75), v0 in (169.75, 189.75)
    assert img[180, 270].tolist() == [250, 0, 200]  # RGB order kept
    assert img[180, 262, 0] == 250 and img[172, 270, 0] == 250 and img[187, 277, 0] == 250
    assert img[180, 256, 0] == 0 and img[193, 270, 0] == 0 and img[166, 270, 0] == 0
    assert img[240, 320].tolist() == [0, 0, 200]
    # the bag-like source: frames on /camera/image at the file's µs x 1000, then the events
    with open_source(f"dataset:dsec_rect:{seq}") as src:
        assert src.topic(IMAGE_TOPIC).count == 3
        msgs = [(t, m) for name, _, t, m in src.messages([IMAGE_TOPIC])]
    assert [t for t, _ in msgs] == [1_000_000_000, 1_050_000_000, 1_100_000_000]
    assert np.array_equal(image_to_array(msgs[1][1]), img)
    # raw (distorted) events: no frames, and the reason names the layout that has them
    with open_source(f"dataset:dsec:{seq}") as src:
        assert [t.name for t in src.topics] == ["/event_camera/events"]
        assert "use dataset:dsec_rect:" in src.no_images_reason


def test_dsec_frames_refusals(tmp_path):
    seq = _dsec_seq(tmp_path)
    (seq / "calibration" / "cam_to_cam.yaml").unlink()
    with open_source(f"dataset:dsec_rect:{seq}") as src:  # events still stream
        assert "no calibration/cam_to_cam.yaml" in src.no_images_reason
    write_calibration(seq, [1000.0, 1000.0, 719.5, 539.5])
    (seq / "images" / "timestamps.txt").write_text("1000000\n1050000\n")
    with pytest.raises(DsecError, match="3 PNG frames but 2 rows in timestamps.txt"):
        DsecFrames(seq)
    (seq / "images" / "timestamps.txt").write_text("1000000\n1050000\n1040000\n")
    with pytest.raises(DsecError, match=r"timestamps.txt: image time stamps not increasing"):
        DsecFrames(seq)
    (seq / "images" / "timestamps.txt").write_text("1000000\n1050000\n1100000\n")
    (seq / "images" / "left" / "rectified" / "000001.png").write_bytes(b"\x89PNG\r\n broken")
    fr = DsecFrames(seq)
    with pytest.raises(DsecError, match="000001.png: not a readable PNG"):
        fr.image(1)
    (seq / "calibration" / "cam_to_cam.yaml").write_text("intrinsics: [unclosed\n")
    with pytest.raises(DsecError, match="cam_to_cam.yaml: not valid YAML"):
        DsecFrames(seq)


def test_eds_corrected_frames_and_ec_frames(tmp_path):
    eds = tmp_path / "02_rocket_earth_light"
    for d in ("images", "images_corrected"):
        (eds / d).mkdir(parents=True)
    with h5py.File(eds / "events_corrected.h5", "w") as f:
        for k, v in (("x", [1, 2]), ("y", [3, 4]), ("t", [10, 20]), ("p", [1, 0])):
            f.create_dataset(k, data=np.array(v))
    for i in range(2):
        raw = np.full((480, 640, 3), 9, np.uint8)
        cor = np.zeros((480, 640, 3), np.uint8)
        cor[..., 0] = 100 + i  # B in OpenCV's order
        cv2.imwrite(str(eds / "images" / f"frame_{i:010d}.png"), raw)
        cv2.imwrite(str(eds / "images_corrected" / f"frame_{i:010d}.png"), cor)
    (eds / "images_timestamps.txt").write_text("15\n25\n")
    s = FeatureTrackSequence(eds, 640, 480)
    ff, why = s.frames()
    assert why is None and ff.times_ns.tolist() == [15_000, 25_000]
    assert ff.image(1)[0, 0].tolist() == [0, 0, 101]  # corrected frames, RGB
    with open_source(f"dataset:eds:{eds}") as src:
        got = [(name, t) for name, _, t, _ in src.messages()]
    # both events fall in one 1 ms packet, stamped with its first event
    assert got == [("/event_camera/events", 10_000), (IMAGE_TOPIC, 15_000),
                   (IMAGE_TOPIC, 25_000)]
    ec = tmp_path / "shapes_translation"
    (ec / "images").mkdir(parents=True)
    (ec / "events.txt").write_text("0.0001 5 6 1\n")
    for i in range(3):
        cv2.imwrite(str(ec / "images" / f"frame_{i:08d}.png"), np.full((180, 240), 7 * i,
                                                                        np.uint8))
    (ec / "images.txt").write_text("".join(f"{0.05 * i:.6f} images/frame_{i:08d}.png\n"
                                           for i in range(3)))
    ff, _ = FeatureTrackSequence(ec, 240, 180).frames()
    assert ff.times_ns.tolist() == [0, 50_000_000, 100_000_000]
    assert ff.image(2).shape == (180, 240, 3) and ff.image(2)[5, 5].tolist() == [14, 14, 14]
    (ec / "images.txt").unlink()
    with pytest.raises(EdsError, match="neither images_timestamps.txt"):
        FeatureTrackSequence(ec, 240, 180).frames()
    (ec / "images").rename(ec / "old")
    with open_source(f"dataset:ec:{ec}") as src:
        assert "no images/ frame folder" in src.no_images_reason


def test_no_frames_refused_by_the_training_import(tmp_path):
    """EVIMO2's event-camera folders (dataset_classical.npz holds 'empty') and raw DSEC events
    cannot feed teto train; the import says why."""
    from support.evimo2 import write_evimo2

    from teto_ros.train.corpus import import_bag
    from teto_ros.train.data import DataError

    root = tmp_path / "scene13_dyn_test_00_000000"
    write_evimo2(root, with_tracks=False)
    np.savez(root / "dataset_classical.npz", empty=np.zeros(0))
    with pytest.raises(DataError, match=r"no image topic.*holds no frames.*flea3_7"):
        import_bag(f"dataset:evimo2:{root}", tmp_path / "s1")
    seq = _dsec_seq(tmp_path)
    with pytest.raises(DataError, match=r"no image topic.*use dataset:dsec_rect:"):
        import_bag(f"dataset:dsec:{seq}", tmp_path / "s2")
    assert K_RECT0[0] == 500.0 and scaled_k_rect1()[2] == 719.5  # the helpers' geometry


@pytest.mark.slow
def test_teto_train_two_steps_from_a_dsec_sequence(tmp_path):
    """``teto train`` with ``data.sources: [dataset:dsec_rect:SEQ]``: a simulated 640x480 clip
    written as DSEC (frames enlarged to 1440x1080 as the frame camera, a calibration mapping
    them back) imports on the event grid with an identity sensor map and trains 2 steps."""
    import json

    import yaml

    from support.dsec import write_sim_as_dsec
    from support.train import TINY_MODEL
    from teto_ros.cli import main
    from teto_ros.sim import make_scene, simulate
    from teto_ros.train.data import SceneCache

    res = simulate(make_scene("ego_objects", 640, 480, seed=3), 0.1, frame_rate=50)
    seq = write_sim_as_dsec(tmp_path / "zurich_city_99_a", res)
    cfg = {"model": {**TINY_MODEL, "iters": 1, "input_size": [64, 64]},
           "data": {"kind": "corpus", "root": str(tmp_path / "corpus"), "T": 4, "bins": 4,
                    "sources": [f"dataset:dsec_rect:{seq}"], "crop_hw": [64, 64],
                    "min_events": 1},
           "teacher": {"name": "frames"},
           "loss": {"queries": 32, "object_from_step": 1},
           "optim": {"lr": 1e-3, "warmup_steps": 1},
           "train": {"steps": 2, "batch_size": 1, "out_dir": str(tmp_path / "out"),
                     "checkpoint_every": 2, "log_every": 1, "threads": 1, "progress": False,
                     "tensorboard": False}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["train", str(tmp_path / "cfg.yaml"), "--max-steps", "2"]) == 0
    c = SceneCache(tmp_path / "corpus" / "zurich_city_99_a")
    frames = np.asarray(c.frames)
    assert c.sensor_map.is_identity and frames.shape == res.frames.shape
    # enlarged x2.25 then brought back by the calibration: the simulator's frames again
    assert np.abs(frames.astype(int) - res.frames.astype(int)).mean() < 1.5
    recs = [json.loads(x) for x in (tmp_path / "out" / "log.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in recs].count("train") == 2
