"""`teto bench track`: option parsing, CLI registration and a tiny known-answer run."""

import json

import numpy as np
import pytest

from teto_ros.bench import parse_sizes
from teto_ros.bench import track as bt
from teto_ros.motion.base import Estimator, MotionOutput, register_backend


@register_backend("_zero_flow_for_bench_test")
class _Zero(Estimator):
    def reset(self, width, height):
        super().reset(width, height)

    def step(self, stack, t_ns, events=None):
        q = self.queries
        if len(q):
            q.update(q.xy, np.ones(len(q), bool), np.ones(len(q), np.float32))
        z = np.zeros((self.height, self.width, 2), np.float32)
        return MotionOutput(int(t_ns), z, None, int(t_ns), q.trackset(), {"total": 0.0})


def test_parsers():
    assert parse_sizes("640x480, 1280x720", min_side=32) == [(640, 480), (1280, 720)]
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        parse_sizes("640by480")
    with pytest.raises(ValueError, match="too small"):
        parse_sizes("8x8", min_side=32)
    assert bt._parse_opts(["max_proc_width=320", "dis_preset=fast", "bins=[-2,-1]"]) == {
        "max_proc_width": 320, "dis_preset": "fast", "bins": [-2, -1]}
    with pytest.raises(bt.TrackBenchError, match="KEY=VALUE"):
        bt._parse_opts(["oops"])


def test_finite_makes_strict_json():
    assert bt._finite({"a": [float("nan"), 1.0], "b": {"c": float("inf")}, "d": 2}) == {
        "a": [None, 1.0], "b": {"c": None}, "d": 2}


def test_zero_backend_epe_equals_gt_magnitude():
    from teto_ros.sim import make_scene, simulate

    r = bt.run_size("_zero_flow_for_bench_test", {"seeding": "none"}, "ego_objects", 64, 48, 3,
                    0.1, 30.0, 0.05,
                    5000, 10, 9, 4)
    assert r["n_outputs"] == 4 and r["size"] == "64x48"
    # recompute the ground truth independently: EPE of a zero flow is the mean GT magnitude
    res = simulate(make_scene("ego_objects", width=64, height=48, seed=3), 0.15,
                   render_frames=False)
    t = res.gt.sensor_t0_ns + int(0.05e9) + int(round(1e9 / 30)) * np.arange(4)
    mags = [np.linalg.norm(res.gt.flow(int(a), int(b)), axis=-1).mean() for a,
            b in zip(t[:-1], t[1:])]
    assert r["flow"]["all"]["epe"] == pytest.approx(float(np.mean(mags)), rel=1e-5)
    assert r["flow"]["all"]["n"] == 3 * 64 * 48
    assert r["flow_ref"] is None
    for key in ("delta_avg", "aj", "oa"):
        assert 0.0 <= r["tap"][key] <= 1.0
    assert r["speed"]["outputs_per_s"] > 0 and r["speed"]["target_hz"] is None


def test_cli_classical_tiny(capsys):
    from teto_ros.cli import main

    rc = main(["bench", "track", "--json", "--sizes", "64x48", "--duration", "0.1", "--warmup",
               "0.05",
               "--n-events", "5000", "--queries", "9", "--moving-queries", "4"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    res = out["results"][0]
    assert out["target"] == "track" and out["backend"] == "classical"
    # slow simulated motion: well under the GT magnitude scale
    assert res["flow"]["all"]["epe"] < 3.0
    assert set(res["speed"]["stages_ms_median"]) >= {"image", "flow", "tracks", "total"}
    assert "live" not in out
    # the machine is recorded with the figures (a VM host can change between runs)
    assert out["host"]["cpu_count"] >= 1 and out["host"]["cpu_model"]


def test_cli_compare_frames_reference_and_seeds(capsys):
    """One run: the primary backend, --compare backends (incl. the frames teacher on RGB
    frames rendered at the output times) on the same simulation, for each --seeds seed."""
    from teto_ros.cli import main

    rc = main(["bench", "track", "--json", "--backend", "zero", "--compare", "frames",
               "--seeds", "3,4", "--sizes", "64x48", "--duration", "0.2", "--warmup", "0.05",
               "--n-events", "3000", "--queries", "9", "--moving-queries", "4"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["compare"] == ["frames"] and out["seeds"] == [3, 4]
    res = out["results"]
    assert [(r["seed"], r["backend"], r["input"]) for r in res] == [
        (3, "zero", "events"), (3, "frames", "rgb"), (4, "zero", "events"), (4, "frames", "rgb")]
    for z, f in (res[:2], res[2:]):
        assert z["n_outputs"] == f["n_outputs"] == 7
        # the RGB teacher sees the (slow, ~0.2 px per step) motion: below zero motion's EPE
        # (= the GT magnitude; measured 0.113 vs 0.197 and 0.088 vs 0.204 px)
        assert f["flow"]["all"]["epe"] < 0.75 * z["flow"]["all"]["epe"]
        assert f["flow_ref"]["all"]["epe"] < 0.8 * z["flow_ref"]["all"]["epe"]
        assert f["tap"]["delta_avg"] > z["tap"]["delta_avg"]
        assert z["flow_ref"] is not None and f["speed"]["outputs_per_s"] > 0
    assert main(["bench", "track", "--seeds", "a,b", "--sizes", "64x48"]) != 0
    assert "--seeds: 'a,b' is not a comma-separated list of integers" in capsys.readouterr().err


def test_cpu_model_reads_proc_cpuinfo(tmp_path, monkeypatch):
    import builtins

    from teto_ros import bench

    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Example CPU 9000 @ 3.0GHz\n")
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda f, *a,
                        **k: real_open(fake if f == "/proc/cpuinfo" else f, *a, **k))
    assert bench.cpu_model() == "Example CPU 9000 @ 3.0GHz"


def test_speed_scales_the_scene_motion():
    # --speed: the preset's motions scaled (make_scene's speed), so a faster held-out cell
    slow = bt.simulate_case("ego_only", 64, 48, 5, 0.1, 30.0, 0.05)
    fast = bt.simulate_case("ego_only", 64, 48, 5, 0.1, 30.0, 0.05, speed=3.0)
    assert fast["speed"] == 3.0 and slow["speed"] == 1.0
    t0, t1 = int(slow["times"][0]), int(slow["times"][1])
    f1 = np.linalg.norm(slow["gt"].flow(t0, t1), axis=-1).mean()
    f3 = np.linalg.norm(fast["gt"].flow(t0, t1), axis=-1).mean()
    assert f1 > 0.05 and f3 == pytest.approx(3.0 * f1, rel=0.15)
