"""encode_output: the node's CDR sink and the bag's object sink give the same messages."""

from __future__ import annotations

import numpy as np

from teto_ros.contract.messages import RosbagsFactory, cloud_to_records, image_to_array
from teto_ros.contract.output import OutputSink, encode_output
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.contract.topics import OUTPUT_TOPICS
from teto_ros.motion.base import MotionOutput, TrackSet
from teto_ros.motion.pipeline import PipelineOutput

W, H = 12, 8
T_ROS, T_MASK = 5_000_000_123, 4_990_000_000


class ListSink(OutputSink):
    def __init__(self, factory, images_as_cdr, wanted=None):
        super().__init__(factory, frame_id="cam", marker_scale=0.002, images_as_cdr=images_as_cdr)
        self.sent: list = []
        self.wanted = wanted
        self.flow_calls = 0

    def wants(self, name):
        return self.wanted is None or name in self.wanted

    def put(self, name, t_ns, msg):
        self.sent.append((name, t_ns, msg))

    def flow_sent(self, output):
        self.flow_calls += 1


def _output(with_images=True):
    rng = np.random.default_rng(3)
    flow = rng.normal(size=(H, W, 2)).astype(np.float32)
    tracks = TrackSet(ids=[4, 7], xy=[[1.5, 2.0], [9.0, 6.25]], visible=[True, False],
                      confidence=[0.9, 0.2], age=[3, 1])
    motion = MotionOutput(t_ns=1, flow=flow, flow_ref=None, t_ref_ns=0, tracks=tracks)
    rgb = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8) if with_images else None
    mask = rng.random((H, W)) > 0.5
    return PipelineOutput(index=0, t_sensor_ns=1, t_ros_ns=T_ROS, width=W, height=H, motion=motion,
                          n_events=10, mask=mask, mask_t_ros_ns=T_MASK, event_frame=rgb,
                          flow_viz=None if rgb is None else rgb[::-1].copy(), tracks_viz=rgb,
                          history={4: np.array([[0.0, 0.0], [1.5, 2.0]], np.float32)})


def _types():
    return {t.name: t.msgtype for t in OUTPUT_TOPICS}


def test_cdr_sink_and_object_sink_give_equal_messages():
    factory = RosbagsFactory()
    out = _output()
    cdr, obj = ListSink(factory, True), ListSink(factory, False)
    encode_output(out, cdr)
    encode_output(out, obj)
    names = [n for n, _, _ in cdr.sent]
    assert names == ["flow", "tracks", "tracks_markers", "flow_viz", "event_frame", "tracks_viz",
                     "motion_mask"]
    assert names == [n for n, _, _ in obj.sent]
    types = _types()
    for (name, t_c, m_c), (_, t_o, m_o) in zip(cdr.sent, obj.sent):
        assert t_c == t_o == T_ROS  # put at the output time (a bag's log time), masks included
        b_c = m_c if isinstance(m_c, bytes) else factory.serialize(m_c, types[name])
        b_o = m_o if isinstance(m_o, bytes) else factory.serialize(m_o, types[name])
        assert b_c == b_o, name
    assert all(isinstance(m, bytes) for n, _, m in cdr.sent if types[n].endswith("Image"))
    assert not any(isinstance(m, bytes) for n, _, m in obj.sent if types[n].endswith("Image"))
    assert cdr.flow_calls == obj.flow_calls == 1


def test_encoded_messages_carry_the_output():
    factory = RosbagsFactory()
    out = _output()
    sink = ListSink(factory, True)
    encode_output(out, sink)
    got = {n: m for n, _, m in sink.sent}
    ts = factory.typestore
    flow = ts.deserialize_cdr(got["flow"], "sensor_msgs/msg/Image")
    assert flow.encoding == "32FC2" and flow.header.frame_id == "cam"
    assert stamp_to_ns(flow.header.stamp) == T_ROS
    np.testing.assert_array_equal(image_to_array(flow), out.flow)
    mask = ts.deserialize_cdr(got["motion_mask"], "sensor_msgs/msg/Image")
    assert stamp_to_ns(mask.header.stamp) == T_MASK  # the time the causal mask describes
    np.testing.assert_array_equal(image_to_array(mask), np.where(out.mask, 255, 0))
    rec = cloud_to_records(got["tracks"])
    assert rec["id"].tolist() == [4, 7] and rec["visible"].tolist() == [1, 0]
    markers = got["tracks_markers"]
    if isinstance(markers, bytes):
        markers = ts.deserialize_cdr(markers, "visualization_msgs/msg/MarkerArray")
    dots = markers.markers[1]
    assert len(dots.points) == 1  # the visible track only
    assert (dots.points[0].x, dots.points[0].y) == (1.5 * 0.002, 2.0 * 0.002)


def test_only_wanted_and_rendered_topics_are_built():
    sink = ListSink(RosbagsFactory(), True, wanted={"flow", "motion_mask", "event_frame"})
    encode_output(_output(with_images=False), sink)
    assert [n for n, _, _ in sink.sent] == ["flow", "motion_mask"]  # no overlay was rendered
    assert sink.flow_calls == 1
