"""encode_output: the node's CDR sink and the bag's object sink give the same messages."""

from __future__ import annotations

import numpy as np

from support.contract import T_MASK, T_ROS, ListSink, sample_output

from teto_ros.contract.messages import RosbagsFactory, cloud_to_records, image_to_array
from teto_ros.contract.output import encode_output
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.contract.topics import OUTPUT_TOPICS


def _types():
    return {t.name: t.msgtype for t in OUTPUT_TOPICS}


def test_cdr_sink_and_object_sink_give_equal_messages():
    factory = RosbagsFactory()
    out = sample_output()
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


def test_encoded_messages_carry_theoutput():
    factory = RosbagsFactory()
    out = sample_output()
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
    encode_output(sample_output(with_images=False), sink)
    assert [n for n, _, _ in sink.sent] == ["flow", "motion_mask"]  # no overlay was rendered
    assert sink.flow_calls == 1
