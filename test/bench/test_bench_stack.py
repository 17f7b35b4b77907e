"""``teto bench stack``: a small run is exact and reports the huge-page backing it saw."""

import argparse

import numpy as np

from teto_ros.bench import stack as bench_stack
from teto_ros.events import stack_kernels


def _args(**kw):
    base = dict(json=True, size="96x64", rates="0.01,0.2", n=2000, bins=10, output_hz=30.0,
                outputs=4, seed=0, quiet=True)
    base.update(kw)
    return argparse.Namespace(**base)


def test_small_run_is_exact_and_reports_huge_pages():
    """0.01 M ev/s (about 330 events per output: ring_update) and 0.2 M ev/s (about 6 700,
    more than n: rebuild_sum) on a 96x64 sensor: every incremental output equals the full
    rebuild, and each rate reports its outputs' size and their huge-page backing."""
    rep = bench_stack.run(_args())
    assert [r["rate_mev_s"] for r in rep["rates"]] == [0.01, 0.2]
    for r in rep["rates"]:
        assert r["incremental_equals_full"] and r["outputs"] == 4
        assert r["output_kb"] == 96 * 64 * 10 * 4 // 1024
        for kb in r["huge_page_kb"].values():
            assert kb is None or 0 <= kb
    if stack_kernels.load() is not None:
        # the first window (n events, no ring yet) and the next one (which fills the ring)
        assert rep["rates"][0]["incremental_fresh_rebuilds"] == 2
        assert rep["rates"][1]["incremental_fresh_rebuilds"] == 5  # every output


def test_huge_page_kb_counts_only_the_array():
    """A plain small array has no huge pages; the count never exceeds the array's mappings."""
    a = np.zeros(1000, np.float32)
    kb = bench_stack.huge_page_kb(a)
    assert kb is None or kb in (0, 2048)  # at most the huge page holding it
