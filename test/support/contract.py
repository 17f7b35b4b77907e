"""A pipeline output and a sink that records what ``encode_output`` gives it (contract tests)."""

from __future__ import annotations

import numpy as np

from teto_ros.contract.output import OutputSink
from teto_ros.motion.base import MotionOutput, TrackSet
from teto_ros.motion.pipeline import PipelineOutput

W, H = 12, 8
T_ROS, T_MASK = 5_000_000_123, 4_990_000_000


class ListSink(OutputSink):
    """Keeps every message it is given, in order, as (name, t_ns, message)."""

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


def sample_output(with_images=True):
    """A small pipeline output with every field set (images optional)."""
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
