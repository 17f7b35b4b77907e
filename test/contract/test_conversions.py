"""Message conversions (ROS-free part, plus rclpy messages when rclpy is importable)."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.contract.diagnostics import DIAG_ERROR, DIAG_WARN, make_diagnostics
from teto_ros.contract.errors import ConversionError
from teto_ros.contract.messages import (
    RosbagsFactory,
    cloud_to_records,
    flow_fields,
    image_to_array,
    image_fields,
    image_to_rgb,
    make_image,
    make_track_cloud,
    make_track_markers,
    mask_fields,
    track_colors,
    track_markers_builder,
    track_markers_cdr,
    track_markers_cdr_matches,
)
from teto_ros.contract.stamps import split_ns, stamp_to_ns
from teto_ros.nodes.rclpy_factory import RclpyFactory


class _TS:
    """Minimal TrackSet stand-in (the real one lives in teto_ros.motion.base)."""

    def __init__(self, ids, xy, visible, confidence, age):
        self.ids, self.xy, self.visible = ids, xy, visible
        self.confidence, self.age = confidence, age


@pytest.fixture(scope="module")
def rb():
    return RosbagsFactory()


def _tracks():
    return _TS(
        ids=np.array([7, 0, 4_000_000_000], np.uint32),
        xy=np.array([[1.5, 2.25], [639.0, 0.0], [-3.0, 479.75]], np.float32),
        visible=np.array([True, False, True]),
        confidence=np.array([0.5, 0.0, 1.0], np.float32),
        age=np.array([3, 0, 100], np.uint32),
    )


def test_split_and_join_stamp():
    assert split_ns(1_700_000_000_123_456_789) == (1_700_000_000, 123_456_789)
    assert split_ns(0) == (0, 0)
    assert split_ns(-1) == (-1, 999_999_999)  # nanosec always in [0, 1e9)

    class S:
        sec, nanosec = 12, 5

    assert stamp_to_ns(S) == 12_000_000_005
    with pytest.raises(ConversionError):
        split_ns(2**31 * 10**9)


def test_flow_32fc2_layout():
    flow = np.zeros((2, 3, 2), np.float32)
    flow[0, 1] = (1.0, -2.0)
    flow[1, 2] = (0.5, 4.0)
    f = flow_fields(flow)
    assert (f["height"], f["width"], f["encoding"], f["step"],
            f["is_bigendian"]) == (2, 3, "32FC2", 24, False)
    raw = bytes(f["data"])
    assert len(raw) == 2 * 3 * 2 * 4
    vals = np.frombuffer(raw, "<f4")
    # row-major, interleaved dx, dy: pixel (row 0, col 1) is floats 2 and 3
    assert vals[2] == 1.0 and vals[3] == -2.0
    assert vals[(1 * 3 + 2) * 2] == 0.5 and vals[(1 * 3 + 2) * 2 + 1] == 4.0
    with pytest.raises(ConversionError, match="flow must be"):
        flow_fields(np.zeros((4, 4), np.float32))


def test_image_round_trip_with_step_padding(rb):
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = make_image(rb, image_fields(rgb, "rgb8"), 5, "cam")
    back = image_to_array(msg)
    np.testing.assert_array_equal(back, rgb)
    # a padded image (step > width*3) as drivers may publish
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :9] = rgb.reshape(2, 9)
    msg2 = rb("sensor_msgs/msg/Image", height=2, width=3, encoding="bgr8", step=12,
              data=padded.reshape(-1))
    np.testing.assert_array_equal(image_to_rgb(msg2), rgb[..., ::-1])
    bad = rb("sensor_msgs/msg/Image", height=2, width=3, encoding="rgb8", step=9,
             data=np.zeros(10, np.uint8))
    with pytest.raises(ConversionError, match="needs"):
        image_to_array(bad)
    with pytest.raises(ConversionError, match="not supported"):
        image_to_array(rb("sensor_msgs/msg/Image", height=1, width=1, encoding="yuv422", step=2,
                             data=np.zeros(2, np.uint8)))


def test_mask_mono8(rb):
    mask = np.array([[True, False], [False, True]])
    msg = make_image(rb, mask_fields(mask), 0, "cam")
    assert msg.encoding == "mono8" and msg.step == 2
    np.testing.assert_array_equal(image_to_array(msg), [[255, 0], [0, 255]])


def test_track_cloud_fields_and_round_trip(rb):
    t = _tracks()
    msg = make_track_cloud(rb, t, 1_000_000_123, "cam")
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("id", 0, 6, 1), ("x", 4, 7, 1), ("y", 8, 7, 1), ("visible", 12, 2, 1),
        ("confidence", 16, 7, 1), ("age", 20, 6, 1),
    ]
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 3, 24, 72)
    assert msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 123
    # CDR round trip through the typestore, then parse generically
    raw = rb.serialize(msg, "sensor_msgs/msg/PointCloud2")
    back = rb.typestore.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    rec = cloud_to_records(back)
    np.testing.assert_array_equal(rec["id"], t.ids)
    np.testing.assert_array_equal(rec["x"], t.xy[:, 0])
    np.testing.assert_array_equal(rec["y"], t.xy[:, 1])
    np.testing.assert_array_equal(rec["visible"], [1, 0, 1])
    np.testing.assert_array_equal(rec["confidence"], t.confidence)
    np.testing.assert_array_equal(rec["age"], t.age)
    # hand-check bytes of the first point: id 7 little-endian, x = 1.5
    data = bytes(msg.data)
    assert data[:4] == (7).to_bytes(4, "little")
    assert np.frombuffer(data[4:8], "<f4")[0] == 1.5


def test_cloud_parser_handles_foreign_layout(rb):
    # fields in another order with a larger point_step (x float64 at 0, id uint32 at 16)
    rec = np.zeros(2, dtype=np.dtype({"names": ["x", "y", "id"], "formats": ["<f8", "<f4", "<u4"],
                                      "offsets": [0, 8, 16], "itemsize": 32}))
    rec["x"] = [1.25, 2.5]
    rec["y"] = [3, 4]
    rec["id"] = [9, 10]
    pf = [rb("sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=1)
          for n, o, d in (("x", 0, 8), ("y", 8, 7), ("id", 16, 6))]
    msg = rb("sensor_msgs/msg/PointCloud2", height=1, width=2, fields=pf, point_step=32,
             row_step=64,
             data=rec.view(np.uint8).reshape(-1), is_dense=True)
    out = cloud_to_records(msg)
    np.testing.assert_array_equal(out["x"], [1.25, 2.5])
    np.testing.assert_array_equal(out["id"], [9, 10])
    with pytest.raises(ConversionError, match="no field 'visible'"):
        cloud_to_records(msg, required=("visible",))
    short = rb("sensor_msgs/msg/PointCloud2", height=1, width=3, fields=pf, point_step=32,
               row_step=96,
               data=rec.view(np.uint8).reshape(-1), is_dense=True)
    with pytest.raises(ConversionError, match="need"):
        cloud_to_records(short)


def test_empty_tracks(rb):
    t = _TS(np.zeros(0, np.uint32), np.zeros((0, 2), np.float32), np.zeros(0, bool),
            np.zeros(0, np.float32),
            np.zeros(0, np.uint32))
    msg = make_track_cloud(rb, t, 0, "cam")
    assert msg.width == 0 and len(msg.data) == 0
    assert cloud_to_records(msg).shape == (0,)
    ma = make_track_markers(rb, t, 0, "cam")
    assert [m.action for m in ma.markers][:1] == [3]


def test_markers(rb):
    t = _tracks()
    hist = {7: np.array([[0.0, 0.0], [1.0, 1.0], [1.5, 2.25]]),
            4_000_000_000: np.array([[-3.0, 479.75]])}
    ma = make_track_markers(rb, t, 10, "cam", history=hist, scale=0.01)
    deleteall, points, lines = ma.markers
    assert deleteall.action == 3
    assert points.type == 8 and len(points.points) == 2  # invisible track 0 not drawn
    assert (points.points[0].x == pytest.approx(0.015)
            and points.points[0].y == pytest.approx(0.0225))
    # 2 segments of track 7; track 4e9 has one point
    assert lines.type == 5 and len(lines.points) == 4
    assert len(points.colors) == len(points.points)
    raw = rb.serialize(ma, "visualization_msgs/msg/MarkerArray")
    back = rb.typestore.deserialize_cdr(raw, "visualization_msgs/msg/MarkerArray")
    assert back.markers[1].ns == "tracks"


def test_track_colors_stable():
    c1 = track_colors(np.array([1, 2, 3]))
    c2 = track_colors(np.array([3, 1]))
    np.testing.assert_allclose(c1[[2, 0]], c2)
    assert c1.shape == (3, 3) and c1.min() >= 0.0 and c1.max() <= 1.0
    assert not np.allclose(c1[0], c1[1])


def test_diagnostics(rb):
    d = make_diagnostics(rb, 2_500_000_000, "tracker", "cam", DIAG_WARN, "lost",
                         {"a": 1.23456789, "b": 3})
    st = d.status[0]
    assert st.level == 1 and st.name == "tracker"
    assert [(kv.key, kv.value) for kv in st.values] == [("a", "1.23457"), ("b", "3")]
    rb.serialize(d, "diagnostic_msgs/msg/DiagnosticArray")


def test_factory_rejects_unknown(rb):
    with pytest.raises(ConversionError, match="no field"):
        rb("sensor_msgs/msg/Image", nonsense=1)
    with pytest.raises(ConversionError, match="not in the typestore"):
        rb("nope_msgs/msg/Nope")


@pytest.mark.ros
def test_rclpy_messages():
    pytest.importorskip("rclpy", reason="rclpy is not importable (source install/teto_env.sh)")
    pytest.importorskip("sensor_msgs.msg", reason="sensor_msgs is not importable")
    pytest.importorskip("visualization_msgs.msg", reason="visualization_msgs is not importable")
    f = RclpyFactory()
    flow = np.random.default_rng(0).normal(size=(4, 5, 2)).astype(np.float32)
    img = make_image(f, flow_fields(flow), 3_000_000_001, "cam")
    assert img.encoding == "32FC2" and img.step == 40
    np.testing.assert_array_equal(image_to_array(img), flow)
    cloud = make_track_cloud(f, _tracks(), 1, "cam")
    rec = cloud_to_records(cloud)
    np.testing.assert_array_equal(rec["id"], _tracks().ids)
    ma = make_track_markers(f, _tracks(), 1, "cam", history={7: np.zeros((3, 2))})
    assert len(ma.markers) == 3
    pytest.importorskip("diagnostic_msgs.msg", reason="diagnostic_msgs is not importable")
    d = make_diagnostics(f, 1, "n", "h", DIAG_ERROR, "m", {"k": "v"})
    assert d.status[0].level == bytes([2])
    # the rclpy message's CDR reads back through the rosbags typestore with the same content
    # (bytes may differ only in alignment padding, which Fast-CDR leaves uninitialised)
    from rclpy.serialization import serialize_message

    rb = RosbagsFactory()
    back = rb.typestore.deserialize_cdr(serialize_message(img), "sensor_msgs/msg/Image")
    ref = make_image(rb, flow_fields(flow), 3_000_000_001, "cam")
    for name in ("height", "width", "encoding", "is_bigendian", "step"):
        assert getattr(back, name) == getattr(ref, name)
    assert (back.header.stamp.sec, back.header.stamp.nanosec,
            back.header.frame_id) == (3, 1, "cam")
    np.testing.assert_array_equal(back.data, ref.data)
    assert len(serialize_message(img)) == len(rb.serialize(ref, "sensor_msgs/msg/Image"))


@pytest.mark.ros
def test_track_markers_cdr_equals_the_message():
    """The CDR builder gives exactly the MarkerArray that make_track_markers builds: rclpy reads
    the bytes back equal (all fields, nested) to the message object, with and without trails,
    with no visible track, and the rosbags typestore reads them too."""
    pytest.importorskip("rclpy", reason="rclpy is not importable (source install/teto_env.sh)")
    vm = pytest.importorskip("visualization_msgs.msg",
                             reason="visualization_msgs is not importable")
    from rclpy.serialization import deserialize_message, serialize_message

    f = RclpyFactory()
    hist = {7: np.array([[0.0, 1.0], [2.5, 3.0], [4.0, 4.5]]),
            4_000_000_000: np.array([[1.0, 1.0], [2.0, 2.0]])}
    none_visible = _TS(ids=np.array([1], np.uint32), xy=np.zeros((1, 2), np.float32),
                       visible=np.array([False]),
                       confidence=np.zeros(1, np.float32), age=np.zeros(1, np.uint32))
    cases = [(_tracks(), None), (_tracks(), hist), (none_visible, hist), (_tracks(), {})]
    for tracks, history in cases:
        kw = dict(history=history, scale=0.01, point_size=3.0, lifetime_s=0.25)
        ref = make_track_markers(f, tracks, 3_000_000_001, "cam_optical", **kw)
        raw = track_markers_cdr(tracks, 3_000_000_001, "cam_optical", **kw)
        back = deserialize_message(raw, vm.MarkerArray)
        assert back == ref
        assert len(raw) == len(serialize_message(ref))  # same layout, padding included
    # {} history: no trail marker
    assert len(back.markers) == 2 and len(back.markers[1].points) == 2
    rb = RosbagsFactory()
    ros = rb.typestore.deserialize_cdr(raw, "visualization_msgs/msg/MarkerArray")
    assert ([m.id for m in ros.markers] == [0, 1]
            and ros.markers[1].points[0].x == pytest.approx(0.015))
    assert track_markers_cdr_matches(f)  # the node's start-up check passes on the installed type

    class _OtherFactory(RclpyFactory):  # a Marker built differently from the CDR layout
        def __call__(self, typename, **fields):
            if typename == "visualization_msgs/msg/Marker":
                fields["text"] = "x"
            return super().__call__(typename, **fields)

    other = _OtherFactory()
    assert not track_markers_cdr_matches(other)
    build, as_cdr = track_markers_builder(other)  # message objects instead
    assert not as_cdr and build(_tracks(), 1, "cam").markers[1].text == "x"


def test_track_markers_cdr_is_what_rosbags_serialises(rb):
    """ROS-free: the bytes equal the rosbags typestore's serialisation of make_track_markers
    (which zeroes the padding too), so `teto track` writes the bytes the node publishes."""
    hist = {7: np.array([[0.0, 1.0], [2.5, 3.0]])}
    for history in (None, hist):
        ref = make_track_markers(rb, _tracks(), 5_000_000_123, "cam", history=history, scale=0.02)
        raw = track_markers_cdr(_tracks(), 5_000_000_123, "cam", history=history, scale=0.02)
        assert bytes(rb.typestore.serialize_cdr(ref, "visualization_msgs/msg/MarkerArray")) == raw
    assert track_markers_cdr_matches(rb)
    build, as_cdr = track_markers_builder(rb)
    assert as_cdr and build(_tracks(), 5_000_000_123, "cam", history=hist, scale=0.02) == raw
