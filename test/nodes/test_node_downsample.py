"""tracker_node with ``image_downsample`` over real DDS: reduced-size images, a run-time
change, and the one-line warning about large images without a DDS profile (issue 10, item 14)."""

from __future__ import annotations


import numpy as np
import pytest

pytestmark = pytest.mark.ros
pytest.importorskip("rclpy",
                    reason="rclpy is not importable (make setup; source install/teto_env.sh)")
pytest.importorskip("event_camera_msgs.msg",
                    reason="event_camera_msgs is not importable (source install/teto_env.sh)")

from support.ros import (  # noqa: E402
    NODE_START_S,
    SMALL,
    Harness,
    drive,
    event_publisher,
    start_node,
)

from teto_ros.contract.messages import image_to_array  # noqa: E402
from teto_ros.sim.synthetic import SyntheticStream  # noqa: E402

W, H = 320, 240  # a 614 kB ~/flow: more than Fast DDS's default 512 kB segment
NO_PROFILE = {"FASTDDS_DEFAULT_PROFILES_FILE": None, "FASTRTPS_DEFAULT_PROFILES_FILE": None,
              "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
WARNING = "~/flow at 320x240 is 0.6 MB per output, more than Fast DDS's default 512 KB"


def test_downsampled_images_a_run_time_change_and_the_transport_warning():
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from sensor_msgs.msg import Image

    h = Harness(domain=76)
    proc = start_node("tracker_node", 76, {**SMALL, "image_downsample": 2}, env=NO_PROFILE)
    try:
        for name in ("flow", "motion_mask", "event_frame"):
            h.subscribe(f"/tracker_node/{name}", Image)
        pub, cls = event_publisher(h)
        assert h.wait_for(lambda: pub.get_subscription_count() > 0, NODE_START_S)
        stream = SyntheticStream(W, H, rate_eps=300_000, seed=5)
        drive(h, pub, cls, stream, 20.0,
               until=lambda: min(h.count(f"/tracker_node/{n}") for n in
                                 ("flow", "motion_mask", "event_frame")) >= 2)
        for name in ("flow", "motion_mask", "event_frame"):
            m = h.msgs(f"/tracker_node/{name}")[-1]
            assert (m.width, m.height) == (W // 2, H // 2), name
        assert np.isfinite(image_to_array(h.msgs("/tracker_node/flow")[-1])).all()

        cli = h.node.create_client(SetParameters, "/tracker_node/set_parameters")
        assert cli.wait_for_service(timeout_sec=10.0)

        def set_factor(f):
            req = SetParameters.Request()
            req.parameters = [Parameter(name="image_downsample", value=ParameterValue(
                type=ParameterType.PARAMETER_INTEGER, integer_value=f))]
            fut = cli.call_async(req)
            assert h.wait_for(fut.done, 30.0)
            return fut.result().results[0]

        r = set_factor(3)
        assert not r.successful and "'image_downsample' must be one of 1, 2, 4" in r.reason
        assert set_factor(1).successful
        drive(h, pub, cls, stream, 20.0,
               until=lambda: h.msgs("/tracker_node/flow")[-1].width == W)
        m = h.msgs("/tracker_node/flow")[-1]
        assert (m.width, m.height) == (W, H)
    finally:
        rc, out = h.stop(proc)
    assert rc == 0, out
    # one warning, at the first full-size output; none while 160x120 (153.6 kB) was published
    lines = [ln for ln in out.splitlines() if "~/flow at" in ln]
    assert len(lines) == 1 and WARNING in lines[0], out
    assert "FASTDDS_DEFAULT_PROFILES_FILE=" in lines[0] and "image_downsample:=2" in lines[0]
