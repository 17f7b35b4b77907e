"""The ``zero`` baseline backend: zero flow, queries held visible."""

import numpy as np

from teto_ros.motion.base import available_backends, get_backend


def test_zero_backend_holds_queries_and_outputs_zero_flow():
    assert "zero" in available_backends()
    est = get_backend("zero", seeding="none")
    est.reset(40, 30)
    ids = est.add_queries(np.array([[3.5, 4.0], [39.0, 29.0]], np.float32), t_ns=10)
    for t in (10, 20, 30):
        out = est.step(None, t)
    assert out.flow.shape == (30, 40, 2) and not out.flow.any()
    assert out.flow_ref is not None and not out.flow_ref.any() and out.t_ref_ns == 10
    idx = out.tracks.index_of(ids)
    assert np.array_equal(out.tracks.xy[idx], [[3.5, 4.0], [39.0, 29.0]])
    assert out.tracks.visible[idx].all() and np.all(out.tracks.confidence[idx] == 1.0)
    assert est.events_needed(300_000, 10) == 0
