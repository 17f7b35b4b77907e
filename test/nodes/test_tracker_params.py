"""tracker_node's run-time parameters: ``on_set`` only validates (nothing is built, nothing
changes on a refusal), the post-set callback applies an accepted change once.

The node runs in this process (no executor, no DDS traffic): ``set_parameters`` calls both
callbacks synchronously, and :data:`teto_ros.motion.base.ESTIMATORS_BUILT` counts every
estimator constructed here.
"""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.ros
pytest.importorskip("rclpy", reason="rclpy is not importable (make setup; source "
                    "install/teto_env.sh)")
pytest.importorskip("event_camera_msgs.msg", reason="event_camera_msgs is not importable (source "
                    "install/teto_env.sh)")

from rclpy.parameter import Parameter  # noqa: E402
from support.ros import domain_id  # noqa: E402

from teto_ros.models.bundled import bundled_checkpoint  # noqa: E402
from teto_ros.motion.base import ESTIMATORS_BUILT  # noqa: E402


@pytest.fixture
def node():
    import rclpy

    from teto_ros.nodes.tracker_node import TrackerNode

    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx, domain_id=domain_id(96))
    n = TrackerNode(context=ctx, parameter_overrides=[
        Parameter("backend", value="classical"),
        Parameter("estimator_process", value=False),  # the estimator in this process: counted
        Parameter("n_events", value=20_000),
        Parameter("event_topic", value="/test_tracker_params/events"),
    ])
    n.start()
    yield n
    n.shutdown()
    n.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _set(node, name, value):
    (r,) = node.set_parameters([Parameter(name, value=value)])
    return r


def _state(node):
    return (node.config, node.pipeline.config, node.pipeline._estimator,
            node.get_parameter("backend").value, node.get_parameter("backend_options").value,
            node.get_parameter("checkpoint").value)


@pytest.mark.parametrize("name, value, words", [
    ("backend", "magic", ["'backend' must be one of"]),
    ("backend_options", '{"warp_speed": 9}', ["unknown option(s) warp_speed"]),
    ("backend_options", '{"max_proc_width": "wide"}',
     ["option max_proc_width must be int", "'wide'"]),
    ("backend_options", '{"fb_check": "yes"}', ["option fb_check must be bool"]),
    ("backend_options", '{"dis_preset": "warp"}', ["dis_preset must be one of", "'warp'"]),
    ("backend_options", '{"max_proc_width": 8}', ["max_proc_width must be >= 16, got 8"]),
    ("backend_options", "{not json", ["backend_options", "JSON"]),
])
def test_a_bad_value_is_refused_with_its_reason_and_nothing_changes(node, name, value, words):
    before, built = _state(node), dict(ESTIMATORS_BUILT)
    r = _set(node, name, value)
    assert not r.successful
    for w in words:
        assert w in r.reason, r.reason
    assert _state(node) == before  # same config, same estimator object, same parameter values
    assert dict(ESTIMATORS_BUILT) == built  # validation built no estimator


def test_a_missing_or_foreign_checkpoint_is_refused_without_building(node, tmp_path):
    built = dict(ESTIMATORS_BUILT)
    r = _set(node, "checkpoint", str(tmp_path / "none.pt"))
    assert r.successful  # the classical backend does not read a checkpoint
    foreign = tmp_path / "foreign.pt"
    import torch

    torch.save({"weights": torch.zeros(2)}, foreign)
    for ck, why in ((tmp_path / "none.pt", "not found"), (foreign, "not a teto_ros checkpoint")):
        before = _state(node)
        r = node.set_parameters_atomically([Parameter("backend", value="teto"),
                                            Parameter("checkpoint", value=str(ck))])
        assert not r.successful, r.reason
        assert "cannot load checkpoint" in r.reason and why in r.reason, r.reason
        assert _state(node) == before
    assert ESTIMATORS_BUILT["TetoEstimator"] == built.get("TetoEstimator", 0)


def test_validation_of_a_good_checkpoint_reads_its_header_only(node):
    ck = bundled_checkpoint()
    if ck is None:
        pytest.skip("no bundled checkpoint in this installation")
    built = dict(ESTIMATORS_BUILT)
    r = node._on_set_parameters([Parameter("backend", value="teto"),
                                 Parameter("checkpoint", value=str(ck))])
    assert r.successful, r.reason
    assert dict(ESTIMATORS_BUILT) == built and node.config.backend == "classical"  # not applied
    r = node._on_set_parameters([Parameter("backend", value="teto"),
                                 Parameter("checkpoint", value=str(ck)),
                                 Parameter("bins", value=7)])
    assert not r.successful and "expects B=" in r.reason and "bins=7" in r.reason


def test_a_good_value_is_applied_once(node):
    built = ESTIMATORS_BUILT["ClassicalEstimator"]
    old = node.pipeline._estimator
    r = _set(node, "backend_options", '{"refine_iters": 1}')
    assert r.successful, r.reason
    # the applied one only: none for validation
    assert ESTIMATORS_BUILT["ClassicalEstimator"] == built + 1
    assert node.pipeline._estimator is not old and node.pipeline._estimator.refine_iters == 1
    want = {"refine_iters": 1}
    assert node.config.backend_options == node.pipeline.config.backend_options == want
    assert node.get_parameter("backend_options").value == '{"refine_iters": 1}'
    # a parameter that does not rebuild the estimator: applied, nothing built
    r = _set(node, "rate_hz", 15.0)
    assert r.successful and node.pipeline.config.rate_hz == 15.0
    assert ESTIMATORS_BUILT["ClassicalEstimator"] == built + 1
