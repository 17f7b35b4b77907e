"""BS-ERGB / HS-ERGB reader on sequences in the exact layouts, written here."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from teto_ros.datasets import detect_layout, open_source
from teto_ros.datasets.ergb import KNOWN_BROKEN, ErgbError, decode_fixed_point, open_ergb
from teto_ros.datasets.source import EVENT_TOPIC, IMAGE_TOPIC, DatasetSource, packetize
from teto_ros.events.codecs import StreamDecoder
from teto_ros.events.types import make_events

from support.ergb import H, W, _frame, write_ergb, write_sim_as_ergb


def test_decode_fixed_point_rounding_and_wrap():
    raw = np.array([0, 5 * 32 + 15, 5 * 32 + 17, 65535, 65536 - 20], np.uint16)
    # 5.47 -> 5, 5.53 -> 6, -1/32 -> 0, -20/32 = -0.625 -> -1
    assert decode_fixed_point(raw).tolist() == [0, 5, 6, 0, -1]
    assert decode_fixed_point(np.array([-64, 64], np.int32)).tolist() == [-2, 2]


@pytest.mark.parametrize("layout", ["bs_ergb", "hs_ergb"])
def test_sequence_geometry_times_images(tmp_path, layout):
    seq = open_ergb(write_ergb(tmp_path / "s", layout, 4), layout)
    assert len(seq) == 4 and (seq.width, seq.height) == (W, H)
    assert [seq.image_time_ns(i) for i in range(4)] == [1_000_000_000 + k * 1_000_000
                                                        for k in range(4)]
    img = seq.image(2)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == [12, 100, 200]  # RGB, not the file's BGR
    with pytest.raises(IndexError):
        seq.events_between(3)  # 4 frames -> 3 intervals


def test_bs_and_hs_opposite_file_conventions(tmp_path):
    x32 = [3 * 32 + 15, 6 * 32 + 17, 8 * 32, 65535 - 40]  # 3, 7 (rounded up), 8 = W: out, -1: out
    ev = {1: (x32, [2 * 32] * 4, [1_001_100, 1_001_200, 1_001_300, 1_001_400], [1, 0, 1, -1])}
    bs = open_ergb(write_ergb(tmp_path / "bs", "bs_ergb", 3, events=ev), "bs_ergb")
    hs = open_ergb(write_ergb(tmp_path / "hs", "hs_ergb", 3, events=ev), "hs_ergb")
    assert bs.event_file(1).name == "000001.npz"
    assert hs.event_file(1).name == "000002.npz"  # HS: file n holds frames n-1 -> n
    for seq in (bs, hs):
        e = seq.events_between(1)
        assert e["x"].tolist() == [3, 7] and e["y"].tolist() == [2, 2]
        assert e["polarity"].tolist() == [1, 0]
        assert e["t"].tolist() == [1_001_100_000, 1_001_200_000]  # µs -> ns
        e0 = seq.events_between(0)
        assert e0["x"].tolist() == [0] and e0["t"].tolist() == [1_000_010_000]


def test_hs_extra_frames_ignored(tmp_path):
    root = write_ergb(tmp_path / "hs", "hs_ergb", 3)
    cv2.imwrite(str(root / "images_corrected" / "000003.png"), _frame(3))
    assert len(open_ergb(root, "hs_ergb")) == 3  # frame times decide


def test_known_broken_skipped(tmp_path):
    # HS-ERGB 'confetti' file 14 is on the list: interval 13 reads empty
    seq = open_ergb(write_ergb(tmp_path / "confetti", "hs_ergb", 16), "hs_ergb")
    assert 14 in KNOWN_BROKEN["hs_ergb"]["confetti"]
    (seq.root / "events_aligned" / "000014.npz").write_bytes(b"garbage")
    assert seq.is_skipped(13) and not seq.is_skipped(12)
    assert seq.events_between(13).shape == (0,) and seq.skipped == [14]
    assert seq.events_between(12).shape == (1,)
    # an explicit list replaces the default one
    seq2 = open_ergb(seq.root, "hs_ergb", known_broken={})
    with pytest.raises(ErgbError, match="000014.npz: corrupted"):
        seq2.events_between(13)


def test_corrupted_files_clear_errors(tmp_path):
    root = write_ergb(tmp_path / "s", "bs_ergb", 4)
    (root / "events" / "000001.npz").write_bytes(b"PK\x03\x04 not really a zip")
    seq = open_ergb(root, "bs_ergb")
    with pytest.raises(ErgbError, match=r"events/000001.npz: corrupted event file"):
        seq.events_between(1)
    np.savez(root / "events" / "000002.npz", x=np.zeros(2, np.uint16), y=np.zeros(2, np.uint16))
    with pytest.raises(ErgbError, match="000002.npz: no key.s. timestamp, polarity"):
        seq.events_between(2)
    np.savez(root / "events" / "000000.npz", x=np.zeros(2, np.uint16), y=np.zeros(1, np.uint16),
             timestamp=np.zeros(2), polarity=np.zeros(2))
    with pytest.raises(ErgbError, match="different lengths"):
        seq.events_between(0)
    (root / "images" / "000003.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(ErgbError, match="000003.png: not a readable PNG"):
        seq.image(3)
    (root / "images" / "timestamp.txt").write_text("1000\nabc\n")
    with pytest.raises(ErgbError, match=r"timestamp.txt:2: not a time stamp"):
        open_ergb(root, "bs_ergb")
    with pytest.raises(ErgbError, match="no images_corrected/"):
        open_ergb(root, "hs_ergb")


def test_packetize():
    ev = make_events([1, 2, 3, 4], [0] * 4, [1] * 4, [0, 999_999, 1_000_000, 3_500_000])
    assert [p["x"].tolist() for p in packetize(ev, 1_000_000)] == [[1, 2], [3], [4]]
    assert packetize(ev[:0], 1_000_000) == []


def test_source_streams_events_and_frames(tmp_path):
    rng = np.random.default_rng(0)
    ev = {}
    for i in range(3):
        n = 500
        t = np.sort(rng.integers(1_000_000 + i * 1000, 1_000_000 + (i + 1) * 1000, n))
        ev[i] = (rng.integers(0, W * 32, n), rng.integers(0, H * 32, n), t, rng.integers(0, 2, n))
    root = write_ergb(tmp_path / "s", "bs_ergb", 4, events=ev)
    assert detect_layout(root) == "bs_ergb"
    seq = open_ergb(root, "bs_ergb")
    want = np.concatenate([seq.events_between(i) for i in range(3)])
    with open_source(root) as src:
        assert isinstance(src, DatasetSource)
        assert [t.name for t in src.topics] == [EVENT_TOPIC, IMAGE_TOPIC]
        assert [t.name for t in src.event_topics] == [EVENT_TOPIC]
        dec = StreamDecoder(strict=True)
        got, frames, last = [], [], -1
        for topic, msgtype, t, msg in src.messages():
            assert t >= last
            last = t
            if topic == IMAGE_TOPIC:
                frames.append(t)
                continue
            assert msg.encoding == "mono" and msg.width == W
            got.append(dec.decode_message(msg).events)
    got = np.concatenate(got)
    assert np.array_equal(got, want)
    assert frames == [seq.image_time_ns(i) for i in range(4)]
    assert dec.lost_messages == 0
    with pytest.raises(ErgbError, match="no images_corrected/"):  # wrong layout named
        open_source(f"dataset:hs_ergb:{root}")


def test_teto_track_runs_on_an_ergb_sequence(tmp_path):
    from teto_ros.commands.track import run_track
    from teto_ros.io.bags import open_bag
    from teto_ros.sim import make_scene, simulate

    res = simulate(make_scene("ego_objects", 160, 120, seed=1), 0.3)
    root = write_sim_as_ergb(tmp_path / "seq", "hs_ergb", res)
    small = dict(n_events=20_000, mask_n_wide=1_000, mask_n_narrow=100, render_events=3_000,
                 max_tracks=16)
    s = run_track(root, tmp_path / "out.mcap", progress=False, overrides=small, rate=30.0)
    assert s["event_topic"] == EVENT_TOPIC and s["image_topic"] == IMAGE_TOPIC
    n_in = len(res.events[(res.events["t"] >= res.frame_times_ns[0])
                          & (res.events["t"] < res.frame_times_ns[-1])])
    assert s["events_in"] == n_in and s["lost_messages"] == 0
    assert 7 <= s["outputs"] <= 9
    with open_bag(tmp_path / "out.mcap") as r:
        assert r.topic("/tracker_node/flow").count == s["outputs"]


def test_bs_ergb_known_broken_files_listed_and_skipped(tmp_path):
    # the BS-ERGB files TimeLens-XL's loader skips
    assert KNOWN_BROKEN["bs_ergb"]["basket_09"] == (31, 32, 33, 34)
    assert KNOWN_BROKEN["bs_ergb"]["may29_rooftop_handheld_02"] == (17, 70)
    seq = open_ergb(write_ergb(tmp_path / "basket_09", "bs_ergb", 34), "bs_ergb")
    assert seq.is_skipped(31) and not seq.is_skipped(30)  # BS: interval n is file n
    assert seq.events_between(32).shape == (0,) and seq.skipped == [32]
    assert seq.events_between(30)["x"].tolist() == [30 % W]


def test_hs_ergb_coordinate_scale_from_the_data(tmp_path):
    """HS-ERGB: float coordinates are pixels (as public loaders read them), integers that run
    past twice the frame are x32 (the README's form), integers inside the frame pixels."""
    t = [1_000_100, 1_000_200]
    floats = {0: (np.array([2.4, 6.6], np.float32), np.array([1.0, 4.5], np.float32), t, [1, 0])}
    root = write_ergb(tmp_path / "f", "hs_ergb", 3)
    np.savez(root / "events_aligned" / "000001.npz", x=floats[0][0], y=floats[0][1],
             t=np.array(t, np.int64), p=np.array([1, 0], np.int8))
    seq = open_ergb(root, "hs_ergb")
    e = seq.events_between(0)
    assert e["x"].tolist() == [2, 7] and e["y"].tolist() == [1, 4] and seq.coord_scale == 1
    px = {i: ([i + 1, 7], [i, 5], [1_000_000 + 1000 * i + 10] * 2, [1, 1]) for i in range(3)}
    seq2 = open_ergb(write_ergb(tmp_path / "p", "hs_ergb", 4, events=px), "hs_ergb")
    assert seq2.events_between(1)["x"].tolist() == [2, 7] and seq2.coord_scale == 1
    x32 = {i: ([(i + 1) * 32, 7 * 32], [i * 32, 5 * 32], [1_000_000 + 1000 * i + 10] * 2, [1, 1])
           for i in range(3)}
    seq3 = open_ergb(write_ergb(tmp_path / "s", "hs_ergb", 4, events=x32), "hs_ergb")
    assert seq3.events_between(0)["x"].tolist() == [1, 7] and seq3.coord_scale == 32
    # the first file read alone says nothing (an event at 0, 0): the other files decide
    x32[0] = ([0], [0], [1_000_010], [1])
    seq4 = open_ergb(write_ergb(tmp_path / "z", "hs_ergb", 4, events=x32), "hs_ergb")
    assert seq4.events_between(0)["x"].tolist() == [0] and seq4.coord_scale == 32
    assert seq4.events_between(1)["x"].tolist() == [2, 7]
    fixed = open_ergb(seq3.root, "hs_ergb", coord_scale=1)  # an explicit scale wins
    assert fixed.events_between(0).shape == (0,)  # 32, 224 px: outside the 8x6 frame
