"""``teto bench soak``: a short run counts what it fed and samples memory."""

from __future__ import annotations

import pytest

from teto_ros.bench.soak import make_pool, rss_mb, run_soak


def test_pool_packets_and_rss():
    pool, span = make_pool(64, 48, 100_000, 1.0, 0.05)
    assert len(pool) == 50 and span == 50_000_000
    assert [m.time_base for m in pool[:3]] == [0, 1_000_000, 2_000_000]
    assert 50 <= sum(m.n for m in pool) / 50 <= 150  # ~100 events per 1 ms packet
    assert rss_mb(1 << 30) is None and rss_mb(__import__("os").getpid()) > 10


@pytest.mark.slow
def test_short_soak_counts_every_event_it_fed():
    seen = []
    d = run_soak(0.08, 200_000, width=96, height=72, sample_s=1.0, warmup_s=0.0,
                 pool_s=0.5, progress=seen.append)
    assert d["messages"] > 1000 and d["lost_messages"] == 0 and d["faults"] == {}
    # every event fed is buffered (libcaer_cmp decodes exactly; no jump); how many could be
    # fed depends on the machine's load
    assert d["events_in"] == d["events_sent"] > 0
    # the pool was replayed (0.5 s of events in a ~5 s run) without a time reset
    assert d["messages"] > 2 * 500 and d["time_resets"] == 0
    assert len(d["samples"]) == len(seen) >= 3
    assert all(s["total_rss_mb"] > 0 and s["child_rss_mb"] for s in d["samples"])
    assert d["outputs"] > 0 and d["worker_errors"] == 0
