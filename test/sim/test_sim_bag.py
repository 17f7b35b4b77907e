"""Simulated bags: written by the project's BagWriter,
read back, decoded, and the bundled sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from support import REPO_ROOT
from teto_ros.sim import load_ground_truth, make_scene, simulate
from teto_ros.sim.record import (
    DEFAULT_EPOCH_NS,
    EVENT_TOPIC,
    IMAGE_TOPIC,
    packet_bounds,
    write_sim_bag,
)

from teto_ros.io import bags
from teto_ros.events import codecs

REPO = REPO_ROOT
SAMPLE = REPO / "bags" / "sample"


def read_stream(path):
    """All events (decoded in order with one StreamDecoder),
    packets' (seq, stamp, first t), images."""
    dec = codecs.StreamDecoder(strict=True)
    evs, meta, imgs = [], [], []
    from teto_ros.contract.messages import image_to_array
    from teto_ros.contract.stamps import stamp_to_ns

    with bags.open_bag(path) as r:
        topics = {t.name: t for t in r.topics}
        for topic, _mt, t_log, msg in r.messages():
            if topic == EVENT_TOPIC:
                d = dec.decode_message(msg)
                evs.append(d.events)
                st = stamp_to_ns(msg.header.stamp)
                meta.append((int(msg.seq), st, t_log,
                             int(d.events["t"][0]) if d.events.size else None, msg.encoding,
                             int(msg.time_base)))
            elif topic == IMAGE_TOPIC:
                imgs.append((stamp_to_ns(msg.header.stamp), image_to_array(msg), msg.encoding))
    return topics, np.concatenate(evs) if evs else None, meta, imgs, dec


def test_packet_bounds():
    t = np.array([0, 10, 999, 1000, 2500, 2600, 9000], np.int64)
    assert packet_bounds(t, 0, 1000) == [(0, 3), (3, 4), (4, 6), (6, 7)]
    assert packet_bounds(np.zeros(0, np.int64), 0, 1000) == []


@pytest.mark.parametrize("compress", [False, True])
def test_simulated_bag_round_trip(tmp_path, compress):
    res = simulate(make_scene("ego_objects", 96, 72, seed=2, speed=6.0), 0.03, frame_rate=100.0,
                   contrast_on=0.1, contrast_off=0.1)
    out = write_sim_bag(res, tmp_path / "b", compress=compress)
    if compress:
        from mcap.reader import make_reader

        with open(next(out.glob("*.mcap")), "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        assert chunks and all(c.compression == "zstd" for c in chunks)
    topics, ev, meta, imgs, dec = read_stream(out)
    assert set(topics) == {EVENT_TOPIC, IMAGE_TOPIC}
    assert topics[EVENT_TOPIC].msgtype == "event_camera_msgs/msg/EventPacket"
    assert topics[IMAGE_TOPIC].msgtype == "sensor_msgs/msg/Image"
    q = topics[EVENT_TOPIC].qos_profiles[0]
    assert (q["reliability"], q["history"], q["depth"],
            q["durability"]) == ("best_effort", "keep_last", 1000, "volatile")
    # events decode exactly (1 us time quantum = evt3 resolution)
    assert ev.size == res.events.size > 1000
    np.testing.assert_array_equal(ev, res.events)
    assert dec.lost_messages == 0
    seqs = [m[0] for m in meta]
    assert seqs == list(range(len(meta)))
    for _seq, stamp, t_log, t_first, enc, tb in meta:
        assert (enc, tb) == ("evt3", 0)
        assert stamp == t_log == DEFAULT_EPOCH_NS + t_first
    # ~1 ms packets: no packet spans more than 1 ms of sensor time
    firsts = np.array([m[3] for m in meta])
    assert np.all(np.diff((firsts - res.gt.t_start_ns) // 1_000_000) >= 1)
    # images
    assert len(imgs) == 4
    for (st, img, enc), ft, fr in zip(imgs, res.frame_times_ns, res.frames):
        assert enc == "rgb8" and st == DEFAULT_EPOCH_NS + ft
        np.testing.assert_array_equal(img, fr)
    gt = load_ground_truth(out)
    assert gt.extra["epoch_ns"] == DEFAULT_EPOCH_NS and gt.extra["n_events"] == ev.size
    np.testing.assert_array_equal(gt.flow(gt.t_start_ns, gt.t_end_ns),
                                  res.gt.flow(res.gt.t_start_ns, res.gt.t_end_ns))
    with pytest.raises(ValueError, match="exists"):
        write_sim_bag(res, out)


def test_teto_simulate_command(tmp_path, capsys):
    from teto_ros.cli import main

    out = tmp_path / "s"
    argv = ["simulate", "--out", str(out), "--width", "64", "--height", "48", "--duration",
            "0.02", "--frame-rate", "50", "--seed", "3", "--no-progress"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames"] == 2 and summary["events"] > 0
    gt = load_ground_truth(out)
    assert (gt.width, gt.height, gt.scene.seed) == (64, 48, 3)
    assert gt.t_end_ns - gt.t_start_ns == 20_000_000
    assert main(argv) == 1  # exists already: one-line error
    assert "exists already" in capsys.readouterr().err
    assert main(argv[:-1] + ["--scene", "nope", "--overwrite", "--no-progress"]) == 1
    assert "unknown scene" in capsys.readouterr().err


def test_bundled_sample_bag():
    if not (SAMPLE / "metadata.yaml").exists():
        pytest.skip(f"no bundled sample bag at {SAMPLE}")
    gt = load_ground_truth(SAMPLE)
    assert (gt.width, gt.height) == (640, 480)
    with bags.open_bag(SAMPLE) as r:
        topics = {t.name: t for t in r.topics}
        assert topics[EVENT_TOPIC].count == gt.extra["n_packets"]
        dec = codecs.StreamDecoder(strict=True)
        n = 0
        t_prev = -1
        for topic, _mt, _t, msg in r.messages(topics=[EVENT_TOPIC]):
            d = dec.decode_message(msg)
            n += d.events.size
            if d.events.size:
                assert d.events["t"][0] >= t_prev
                t_prev = int(d.events["t"][-1])
            if n > 200_000:
                break
        assert n > 200_000 and dec.lost_messages == 0
    assert gt.t_start_ns <= t_prev <= gt.t_end_ns
    m = gt.moving_mask(gt.t_start_ns)
    assert 0.02 < m.mean() < 0.6
