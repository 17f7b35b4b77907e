"""QueryManager: user queries, add/remove, death and re-seeding; TrackSet; registry."""

import numpy as np
import pytest

from teto_ros.motion.base import (
    BackendError,
    Estimator,
    MotionInputError,
    MotionOutput,
    TrackSet,
    accumulate_flow,
    available_backends,
    check_stack,
    get_backend,
    register_backend,
)
from teto_ros.motion.queries import QueryError, QueryManager


def test_add_remove_and_ids_are_never_reused():
    q = QueryManager(max_queries=10, seeding="none")
    q.reset(100, 50)
    ids = q.add([[1.0, 2.0], [50.0, 25.0], [99.0, 49.0]], t_ns=5)
    np.testing.assert_array_equal(ids, [0, 1, 2])
    assert q.remove([1, 77]) == 1
    np.testing.assert_array_equal(q.ids, [0, 2])
    np.testing.assert_array_equal(q.t_query_ns, [5, 5])
    new = q.add([10, 10])  # a single (2,) point is accepted
    np.testing.assert_array_equal(new, [3])
    q.reset(100, 50)
    assert len(q) == 0
    assert q.add([[0, 0]])[0] == 4


def test_bad_queries_raise_clear_errors():
    q = QueryManager()
    q.reset(64, 48)
    with pytest.raises(QueryError, match="outside the 64x48 image"):
        q.add([[10, 10], [64.5, 3]])
    with pytest.raises(QueryError, match="non-finite"):
        q.add([[np.nan, 1]])
    with pytest.raises(QueryError, match=r"\(N, 2\)"):
        q.add(np.zeros((3, 3)))
    with pytest.raises(QueryError, match="seeding"):
        QueryManager(seeding="random")
    assert issubclass(QueryError, ValueError)


def test_grid_seeding_respects_max_and_spacing():
    q = QueryManager(max_queries=12, seeding="grid")
    q.reset(120, 90)  # spacing sqrt(120*90/12) = 30 px -> 4 x 3 grid
    ids = q.reseed()
    assert len(ids) == 12 and len(q) == 12
    assert not q.user.any()
    # candidates at 4 + 15 + 30 k
    np.testing.assert_allclose(np.unique(q.xy[:, 0]), [19, 49, 79, 109])
    np.testing.assert_allclose(np.unique(q.xy[:, 1]), [19, 49, 79])
    assert len(q.reseed()) == 0  # full


def test_dead_seeds_are_replaced_and_user_queries_persist():
    q = QueryManager(max_queries=4, seeding="grid", patience=2, min_confidence=0.5)
    q.reset(80, 80)  # spacing 40 -> candidates (24, 24), (24, 64), (64, 24), (64, 64)
    user = q.add([[24.0, 24.0]])
    seeds = q.reseed()
    assert len(seeds) == 3  # the candidate at the user query is taken
    assert {tuple(p) for p in q.xy[~q.user].tolist()} == {(64.0, 24.0), (24.0, 64.0), (64.0, 64.0)}
    # move everything off the image: seeds die at once, the user query stays (invisible)
    dead = q.update(q.xy + 200.0)
    assert set(dead.tolist()) == set(seeds.tolist())
    np.testing.assert_array_equal(q.ids, user)
    assert not q.visible[0] and q.confidence[0] == 0.0
    # low confidence kills seeds only after `patience` updates
    q.remove(user)
    s = q.reseed()
    assert len(s) == 4
    assert len(q.update(q.xy, confidence=np.full(4, 0.1))) == 0
    d = q.update(q.xy, confidence=[0.1, 0.9, 0.1, 0.1])
    assert len(d) == 3 and len(q) == 1
    np.testing.assert_array_equal(q.age, [2])
    assert len(q.reseed()) == 3



def test_held_seeds_survive_their_occlusion_but_not_leaving_the_image():
    # a held seed (occluded, still followed by the estimator) is reported invisible without
    # counting towards its death; an invisible seed that is not held dies after `patience`
    q = QueryManager(max_queries=3, seeding="grid", patience=2, min_distance=30)
    q.reset(90, 40)
    q.reseed()
    assert len(q) == 3
    occluded, lost = q.ids[0], q.ids[1]
    for _ in range(4):
        q.update(q.xy, visible=~np.isin(q.ids, [occluded, lost]), held=q.ids == occluded)
    np.testing.assert_array_equal(q.ids, [occluded, occluded + 2])
    assert not q.visible[0] and q.visible[1]
    # held but outside the image: dies at once
    dead = q.update(q.xy - 500.0, visible=np.zeros(2, bool), held=np.ones(2, bool))
    assert len(dead) == 2 and len(q) == 0

def test_corner_seeding_finds_corners():
    img = np.zeros((60, 80), np.float32)
    img[20:40, 30:50] = 1.0  # a square: 4 corners
    q = QueryManager(max_queries=4, seeding="corners", min_distance=5)
    q.reset(80, 60)
    q.reseed(image=img)
    assert len(q) == 4
    corners = np.array([[30, 20], [49, 20], [30, 39], [49, 39]], float)
    d = np.linalg.norm(q.xy[:, None, :] - corners[None], axis=2).min(axis=1)
    assert d.max() < 2.5


def test_trackset_types_and_select():
    t = TrackSet(ids=[3, 1, 2], xy=[[0, 0], [1, 1], [2, 2]], visible=[1, 0, 1],
                 confidence=[1, 0.5, 0.2], age=[0, 1, 2])
    assert t.ids.dtype == np.uint32 and t.xy.dtype == np.float32 and t.visible.dtype == bool
    s = t.select([2, 3, 9])
    np.testing.assert_array_equal(s.ids, [2, 3])
    np.testing.assert_array_equal(s.xy, [[2, 2], [0, 0]])
    assert len(TrackSet.empty()) == 0


def test_accumulate_flow_composes_affine_fields():
    h, w = 30, 40
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    ref = np.dstack([np.full((h, w), 2.0), np.full((h, w), -1.0)]).astype(np.float32)
    step = np.dstack([0.1 * gx, 0.05 * gy]).astype(np.float32)
    acc = accumulate_flow(ref, step)
    # p -> p + (2, -1) -> then + (0.1 (x + 2), 0.05 (y - 1))
    np.testing.assert_allclose(acc[10, 10], [2 + 0.1 * 12, -1 + 0.05 * 9], atol=1e-2)
    with pytest.raises(MotionInputError):
        accumulate_flow(ref, step[:5])


def test_check_stack():
    assert check_stack(np.zeros((4, 5))).shape == (4, 5, 1)
    with pytest.raises(MotionInputError, match="reset to 6x4"):
        check_stack(np.zeros((4, 5, 2)), width=6, height=4)
    with pytest.raises(MotionInputError, match="expected an"):
        check_stack(np.zeros(5))


def test_registry_lazy_and_errors():
    assert "classical" in available_backends()
    est = get_backend("classical")
    assert est.name == "classical" and isinstance(est, Estimator)
    with pytest.raises(BackendError, match="unknown motion backend 'nope'"):
        get_backend("nope")

    @register_backend("_test_const")
    class Const(Estimator):
        def reset(self, width, height):
            super().reset(width, height)

        def step(self, stack, t_ns, events=None):
            self._require_reset()
            return MotionOutput(t_ns, np.zeros((self.height, self.width, 2), np.float32), None,
                                t_ns,
                                self.queries.trackset(), {"total": 0.0})

    e = get_backend("_test_const", seeding="none")
    assert e.name == "_test_const"
    with pytest.raises(MotionInputError, match="before reset"):
        e.step(np.zeros((2, 2, 1)), 0)
    e.reset(8, 6)
    ids = e.add_queries([[1, 1], [2, 2]])
    assert e.remove_queries(ids[:1]) == 1
    assert len(e.step(np.zeros((6, 8, 1)), 0).tracks) == 1
