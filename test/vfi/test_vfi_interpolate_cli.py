"""``teto interpolate``: output bag layout and stamps, video, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from support import StopAfter
from teto_ros.cli import main
from teto_ros.commands.interpolate import OUTPUT_TOPIC, run_interpolate
from teto_ros.contract.messages import image_to_array
from teto_ros.io.bags import BagWriter, open_bag
from teto_ros.io.msgs import event_packet, image
from teto_ros.sim.record import DEFAULT_EPOCH_NS, make_evt3_encoder, write_sim_bag


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory, translating_sim):
    return write_sim_bag(translating_sim, tmp_path_factory.mktemp("vfi") / "bag")


def _read(path):
    with open_bag(path) as r:
        topics = [(t.name, t.msgtype) for t in r.topics]
        msgs = [(t_log, m) for _, _, t_log, m in r.messages()]
    return topics, msgs


def _stamp(m):
    return int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)


@pytest.mark.slow
def test_output_bag_layout_stamps_and_video(sim_bag, translating_sim, tmp_path):
    out, video = tmp_path / "o.mcap", tmp_path / "o.mp4"
    s = run_interpolate(sim_bag, out, 4, video=video, progress=False)
    assert s["input_frames"] == 3 and s["output_frames"] == 3 + 2 * 3 and s["intervals"] == 2
    topics, msgs = _read(out)
    assert topics == [(OUTPUT_TOPIC, "sensor_msgs/msg/Image")]
    stamps = [_stamp(m) for _, m in msgs]
    inputs = [DEFAULT_EPOCH_NS + int(t) for t in translating_sim.frame_times_ns]
    want = []
    for a, b in zip(inputs, inputs[1:]):
        want += [a + i * (b - a) // 4 for i in range(4)]
    assert stamps == want + [inputs[-1]]  # in time order, targets at t0 + i (t1 - t0) / K
    assert [t for t, _ in msgs] == stamps  # logged at their stamps
    for j in range(3):  # every input frame unchanged at its own stamp
        m = msgs[4 * j][1]
        assert m.encoding == "rgb8" and m.header.frame_id == "camera"
        np.testing.assert_array_equal(image_to_array(m), translating_sim.frames[j])
    import av

    with av.open(str(video)) as c:
        st = c.streams.video[0]
        assert st.codec_context.name == "h264"
        frames = list(c.decode(video=0))
    assert len(frames) == 9 and (frames[0].width, frames[0].height) == (160, 120)
    pts = [f.time for f in frames]
    np.testing.assert_allclose(np.diff(pts), 0.0125, atol=1e-4)  # 80 frames/s


def test_side_by_side_video_and_range(sim_bag, tmp_path):
    s = run_interpolate(
        sim_bag,
        tmp_path / "d",
        2,
        video=tmp_path / "v.mp4",
        side_by_side=True,
        backend="blend",
        start_s=0.04,
        progress=False,
    )
    assert s["input_frames"] == 2 and s["output_frames"] == 3  # frames at 50 and 100 ms
    import av

    with av.open(str(tmp_path / "v.mp4")) as c:
        frames = list(c.decode(video=0))
    assert len(frames) == 3 and frames[0].width == 320


def _bag(path, frames, stamps, events=True, width=160, height=120):
    enc = make_evt3_encoder()
    from teto_ros.events.types import EVENT_DTYPE

    with BagWriter(path, storage="mcap") as bw:
        if events:
            bw.add_topic("/ev", "event_camera_msgs/msg/EventPacket", qos="sensor")
        if frames:
            bw.add_topic("/img", "sensor_msgs/msg/Image", qos="reliable")
        for k, (f, st) in enumerate(zip(frames, stamps)):  # logged in order, stamped as given
            bw.write("/img", stamps[0] + k * 10**8, image(f, "rgb8", stamp_ns=st))
        if events:
            ev = np.zeros(100, EVENT_DTYPE)
            ev["x"], ev["y"], ev["t"] = np.arange(100) % width, 5, np.arange(100) * 1000
            bw.write(
                "/ev",
                stamps[0] if stamps else 0,
                event_packet(
                    enc.encode(ev),
                    width,
                    height,
                    encoding="evt3",
                    stamp_ns=stamps[0] if stamps else 0,
                ),
            )
    return path


@pytest.mark.parametrize(
    "case, match",
    [
        ("no_images", "no image topic .* to interpolate; topics are: /ev"),
        ("one_frame", "/img has 1 image.*at least two"),
        ("unsorted", "/img image 2 .*stamps must increase"),
        ("sizes", "/img image 1 .*size 80x60.*differs"),
        ("no_events", "no event topic"),
    ],
)
def test_bad_input_one_line_error(tmp_path, capsys, case, match):
    f = np.zeros((120, 160, 3), np.uint8)
    t = 1_000_000_000
    frames, stamps, events = [f, f, f], [t, t + 10**8, t + 2 * 10**8], True
    if case == "no_images":
        frames, stamps = [], []
    elif case == "one_frame":
        frames, stamps = [f], [t]
    elif case == "unsorted":
        stamps = [t, t + 2 * 10**8, t + 10**8]
    elif case == "sizes":
        frames = [f, np.zeros((60, 80, 3), np.uint8), f]
    elif case == "no_events":
        events = False
    bag = _bag(tmp_path / "b", frames, stamps, events=events)
    rc = main(
        [
            "interpolate",
            str(bag),
            "--out",
            str(tmp_path / "o.mcap"),
            "--factor",
            "2",
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert __import__("re").search(match, err), err
    assert not (tmp_path / "o.mcap").exists()  # nothing half-written


def test_a_stop_request_writes_the_frames_completed_so_far(sim_bag, tmp_path):
    full = run_interpolate(sim_bag, tmp_path / "full.mcap", 4, progress=False)
    want = [_stamp(m) for _, m in _read(tmp_path / "full.mcap")[1]]
    with open_bag(sim_bag) as r:
        n_msgs = sum(t.count for t in r.topics)
    s = run_interpolate(sim_bag, tmp_path / "cut.mcap", 4, progress=False,
                        stop=StopAfter(n_msgs - 1))  # stops before the last message
    i = s["interrupted"]
    assert full["interrupted"] is None and i["signal"] == "SIGINT"
    assert i["messages_read"] == n_msgs - 1 and i["bag_time_reached_ns"] > DEFAULT_EPOCH_NS
    got = [_stamp(m) for _, m in _read(tmp_path / "cut.mcap")[1]]
    # what was written is what the full run wrote up to there, in order (the final interval,
    # which needed the last message, is not)
    assert 0 < len(got) == s["output_frames"] < len(want) and got == want[:len(got)]
    assert s["read"]["complete"] and s["read"]["missing_messages"] == {}
    # stopped before any frame was complete: nothing is written, nothing left behind
    s = run_interpolate(sim_bag, tmp_path / "none.mcap", 4, progress=False, stop=StopAfter(0))
    assert s["output_frames"] == 0 and s["out"] is None and s["interrupted"]["messages_read"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "full.mcap"]
