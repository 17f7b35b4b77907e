"""``teto eval ...`` writes JSON + Markdown + PNGs, and ``teto eval report`` gathers them."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from teto_ros.cli import main as cli_main
from teto_ros.datasets.dsec import write_flow_png

SIM = ["--size", "64x48", "--duration", "0.2", "--queries", "8"]


def _doc(path):
    d = json.loads(path.read_text())
    assert d["teto_eval"] == 1
    return d


def _png_ok(path):
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 50 and img.shape[1] > 50, path


def test_sim_track_flow_oats_and_report(tmp_path, capsys):
    out = tmp_path / "res"
    assert cli_main(["eval", "track", "--out", str(out), *SIM, "--moving-queries", "2"]) == 0
    assert cli_main(["eval", "flow", "--out", str(out), *SIM]) == 0
    assert cli_main(["eval", "oats", "--out", str(out), *SIM]) == 0
    t, f, o = _doc(out / "track.json"), _doc(out / "flow.json"), _doc(out / "oats.json")
    assert 0.0 <= t["result"]["tap"]["delta_avg"] <= 1.0 and t["result"]["mode"].startswith("str")
    assert f["result"]["all"]["n"] == 64 * 48 * (len(f["result"]["per_step_epe"]))
    assert set(f["result"]["all"]) >= {"epe", "out_1px_pct", "out_2px_pct", "out_3px_pct"}
    r = o["result"]["per_scene"]["ego_objects"]
    assert 0.0 <= r["oats_0"] <= r["oats_16"] <= 1.0 and r["n_scored_queries"] > 0
    for d in (t, f, o):
        for img in d["images"]:
            _png_ok(out / img)
    md = (out / "track.md").read_text()
    assert "| set | δ1 |" in md and "query-first" in md
    capsys.readouterr()
    assert cli_main(["eval", "report", str(out)]) == 0
    rep = (out / "report.md").read_text()
    for title in ("Point tracking", "Optical flow", "OATS"):
        assert title in rep
    assert "![flow_epe.png](flow_epe.png)" in rep
    assert cli_main(["eval", "report", str(out), "--format", "html"]) == 0
    html = (out / "report.html").read_text()
    assert html.count("<img src=") == len(t["images"]) + len(f["images"]) + len(o["images"])
    assert "<table>" in html
    (tmp_path / "empty").mkdir()
    assert cli_main(["eval", "report", str(tmp_path / "empty")]) == 1
    assert "no teto eval results" in capsys.readouterr().err


def test_file_inputs_flow_pngs_evimo2_and_oats_labels(tmp_path):
    out = tmp_path / "res"
    gt, pr = tmp_path / "gt", tmp_path / "pr"
    flow = np.zeros((8, 10, 2))
    for i in range(2):
        write_flow_png(gt / f"{i:06d}.png", flow)
        write_flow_png(pr / f"{i:06d}.png", flow + [1.5, 2.0])  # EPE 2.5 everywhere
    assert cli_main(["eval", "flow", "--out", str(out), "--pred", str(pr), "--gt", str(gt),
                     "--mode-note", "TETO sliding mode"]) == 0
    res = _doc(out / "flow.json")["result"]
    m = res["mean"]
    assert m["epe"] == 2.5 and m["out_2px_pct"] == 100.0 and m["out_3px_pct"] == 0.0
    assert res["mode"] == "TETO sliding mode"  # every number says how it was made

    seq = tmp_path / "scene13_dyn_test_00_000000"
    seq.mkdir()
    tracks = np.array([[[1, 2], [5, 5]], [[2, 3], [6, 5]], [[3, 4], [7, 5]]], float)  # T, N, 2
    with h5py.File(seq / "dataset_tracks.h5", "w") as f:
        f["times"] = np.array([0.0, 0.1, 0.2])
        f["tracks"] = tracks
        f["occlusions"] = np.zeros((3, 2), bool)
    pred = tmp_path / "pred.npz"
    np.savez(pred, tracks=tracks.transpose(1, 0, 2), visible=np.ones((2, 3), bool))
    assert cli_main(["eval", "track", "--out", str(out), "--evimo2", str(seq), "--pred",
                     str(pred), "--mode-note", "TETO clip mode"]) == 0
    d = _doc(out / "track.json")
    assert d["result"]["mean"]["delta_1"] == 1.0 and d["result"]["mode"] == "TETO clip mode"

    lab = tmp_path / "labels"
    lab.mkdir()
    for i in range(2):
        m = np.zeros((10, 10), np.uint8)
        m[2:5, 2 + 3 * i:5 + 3 * i] = 1
        cv2.imwrite(str(lab / f"{i:04d}.png"), m)
    oz = tmp_path / "oats.npz"
    np.savez(oz, tracks=np.array([[[3, 3], [3, 3]]], float), visible=np.ones((1, 2), bool),
             object_ids=np.array([1]))
    assert cli_main(["eval", "oats", "--out", str(out), "--labels", str(lab), "--pred",
                     str(oz)]) == 0
    res = _doc(out / "oats.json")["result"]
    r = res["per_scene"]["labels"]
    assert r["oats_0"] == 0.5 and r["oats_2"] == 1.0  # frame 1: 2 px left of the object
    assert res["mode"] == "predictions from file"


def test_iei_real_vs_sim(tmp_path, shared_data):
    bag = shared_data / "real_bags" / "test_data_evt3_trigger"
    out = tmp_path / "res"
    assert cli_main(["eval", "iei", "--out", str(out), "--real", str(bag), "--match", "none",
                     "--size", "64x48", "--duration", "0.05", "--bins", "50"]) == 0
    d = _doc(out / "iei.json")
    r = d["result"]
    assert set(r["sets"]) == {"real (pooled)", "simulated"} and len(r["edges_us"]) == 51
    assert r["real_events"] > 41439  # the bag has 41439 ON events (upstream test suite)
    for s in r["sets"].values():
        width = r["iei_max_us"] / 50
        assert abs(sum(s["density"]) * width - 1.0) < 1e-9
        # the shared log range [1 µs, IEI_max] holds every interval of >= 1 µs
        log_w = np.diff(np.log10(r["log_edges_us"]))
        inside = 1.0 - s["below_log_range"]
        assert abs(float(np.dot(s["log_density"], log_w)) - inside) < 1e-9
    _png_ok(out / d["images"][0])
    # a folder of recordings stands for every recording in it, each also shown alone; the
    # 100-event codec sample (50 µs) is listed as skipped, not pooled
    out2 = tmp_path / "all"
    assert cli_main(["eval", "iei", "--out", str(out2), "--real", str(shared_data / "real_bags"),
                     "--match", "none", "--size", "64x48", "--duration", "0.05",
                     "--bins", "50"]) == 0
    r2 = _doc(out2 / "iei.json")["result"]
    names = sorted(p.name for p in (shared_data / "real_bags").iterdir() if p.is_dir())
    assert sorted(Path(b).name for b in r2["real_recordings"]) == names
    assert list(r2["skipped"]) == ["test_data_mono_cd"]
    used = [n for n in names if n != "test_data_mono_cd"]
    assert set(r2["sets"]) == {"real (pooled)", "simulated"} | {f"real: {n}" for n in used}
    pooled = r2["sets"]["real (pooled)"]["n"]
    assert pooled == sum(r2["sets"][f"real: {n}"]["n"] for n in used)
    assert r2["real_events"] == sum(r2["real_events_per_recording"].values())
    assert r2["recordings"]["real: test_data_libcaer_rollover"]["size"] == [640, 480]


def test_features_command_from_files(tmp_path, capsys):
    from teto_ros.datasets.eds import write_tracks_txt

    t = np.arange(5, dtype=float)
    gt = np.concatenate([np.stack([np.full(5, k), t, t, np.zeros(5)], 1) for k in (1, 2)])
    pred = gt.copy()
    pred[3, 2] += 7.0  # track 1: 7 px off at sample 3 -> lost, age to sample 1 (reference)
    write_tracks_txt(tmp_path / "seq.gt.txt", gt)
    write_tracks_txt(tmp_path / "seq.txt", pred)
    out = tmp_path / "res"
    assert cli_main(["eval", "features", "--out", str(out), "--gt", str(tmp_path / "seq.gt.txt"),
                     "--pred", str(tmp_path / "seq.txt")]) == 0
    d = _doc(out / "features.json")
    m = d["result"]["per_sequence"]["seq"]
    assert m["feature_age"] == pytest.approx((0.25 + 1.0) / 2) and m["inlier_ratio"] == 1.0
    assert m["tracking_error_px"] == pytest.approx(0.0)
    assert "| seq |" in (out / "features.md").read_text()
    _png_ok(out / d["images"][0])
    assert cli_main(["eval", "features", "--out", str(out), "--gt",
                     str(tmp_path / "seq.gt.txt")]) == 1
    assert "give --pred FILE per --gt, or --sequence" in capsys.readouterr().err


def test_evimo2_with_a_backend(tmp_path):
    seq = tmp_path / "scene_a"
    seq.mkdir()
    rng = np.random.default_rng(0)
    n = 40_000
    np.save(seq / "dataset_events_t.npy", np.sort(rng.uniform(0.0, 0.2, n)))
    np.save(seq / "dataset_events_xy.npy",
            np.stack([rng.integers(0, 64, n), rng.integers(0, 48, n)], 1).astype(np.uint16))
    np.save(seq / "dataset_events_p.npy", rng.integers(0, 2, n).astype(np.uint8))
    np.savez(seq / "dataset_info.npz", meta=np.array({"meta": {"res_x": 64, "res_y": 48}},
                                                     dtype=object))
    tracks = np.array([[[10, 10], [30, 20]], [[10, 10], [30, 20]], [[10, 10], [30, 20]]], float)
    with h5py.File(seq / "dataset_tracks.h5", "w") as f:
        f["times"] = np.array([0.1, 0.133, 0.166])
        f["tracks"] = tracks
        f["occlusions"] = np.array([[False, True], [False, False], [False, False]])
    out = tmp_path / "res"
    assert cli_main(["eval", "track", "--out", str(out), "--evimo2", str(seq),
                     "--n-events", "5000"]) == 0
    d = _doc(out / "track.json")
    m = d["result"]["per_scene"]["scene_a"]
    assert m["n_eval"] == 3  # query-first: track 0 from frame 0 (2 frames), track 1 from 1 (1)
    assert 0.0 <= m["delta_avg"] <= 1.0 and "classical" in d["result"]["mode"]
    # ETAP's windows: frames 0.133 and 0.166 only; both tracks are queried at the first
    csv = tmp_path / "val_samples.csv"
    csv.write_text(f"name,t_start,t_end\n{seq.name},0.12,0.2\n")
    assert cli_main(["eval", "track", "--out", str(out), "--etap-samples", str(csv),
                     "--n-events", "5000"]) == 0
    r = _doc(out / "track.json")["result"]
    assert r["per_scene"]["scene_a"]["n_eval"] == 2 and r["windows_s"]["scene_a"] == [0.12, 0.2]


def _in_both_modes(tmp_path, what: str, extra: list[str]) -> dict:
    """``teto eval WHAT --checkpoint`` (test weights) in sliding and clip mode; each result and
    its Markdown name the mode."""
    import torch

    from teto_ros.models.checkpoint import save_teto_checkpoint
    from teto_ros.models.teto import TETO, TETOConfig

    torch.manual_seed(0)
    ckpt = save_teto_checkpoint(tmp_path / "tiny.pt",
                                TETO(TETOConfig(B=4, N=2000, seqlen=4, iters=1)))  # test weights
    out = tmp_path / "res"
    res = {}
    for mode in ("sliding", "clip"):
        assert cli_main(["eval", what, "--out", str(out), "--name", mode, "--size", "64x48",
                         "--duration", "0.2", *extra, "--checkpoint", str(ckpt),
                         "--mode", mode]) == 0
        res[mode] = _doc(out / f"{mode}.json")["result"]
        assert res[mode]["mode"] == mode and f"**{mode}** mode" in \
            (out / f"{mode}.md").read_text()
    return res


@pytest.mark.slow
def test_track_with_a_checkpoint_in_both_modes(tmp_path):
    res = _in_both_modes(tmp_path, "track", ["--queries", "4", "--moving-queries", "0"])
    assert res["sliding"]["tap"]["n_eval"] == res["clip"]["tap"]["n_eval"]


@pytest.mark.slow
def test_flow_with_a_checkpoint_in_both_modes(tmp_path):
    res = _in_both_modes(tmp_path, "flow", [])
    a, b = res["sliding"]["per_frame_epe"], res["clip"]["per_frame_epe"]
    assert len(a) == len(b) >= 4 and res["sliding"]["all"]["n"] == res["clip"]["all"]["n"]
    assert a[0] == pytest.approx(b[0], abs=1e-5)  # frame 1: only the first window covers it


def test_vfi_psnr_ssim_of_png_folders(tmp_path):
    gt, pr = tmp_path / "gt", tmp_path / "pr"
    gt.mkdir()
    pr.mkdir()
    for i in range(2):
        cv2.imwrite(str(gt / f"{i:06d}.png"), np.zeros((16, 16, 3), np.uint8))
        cv2.imwrite(str(pr / f"{i:06d}.png"), np.full((16, 16, 3), 51, np.uint8))  # 0.2
    out = tmp_path / "res"
    assert cli_main(["eval", "vfi", "--out", str(out), "--pred", str(pr), "--gt", str(gt)]) == 0
    d = _doc(out / "vfi.json")
    r = d["result"]
    assert abs(r["psnr_db"] - 10 * np.log10(1 / 0.04)) < 1e-9 and r["n_frames"] == 2
    assert "PSNR" in (out / "vfi.md").read_text()  # one command: JSON, Markdown and a plot
    assert d["images"]
    for img in d["images"]:
        _png_ok(out / img)


def test_vfi_per_sample_and_per_sequence_averages(tmp_path):
    """Two sequences (subfolders), 1 and 3 frames, errors 0.2 and 0.1: per frame the mean
    PSNR weighs the second sequence 3 times, per sequence once."""
    gt, pr = tmp_path / "gt", tmp_path / "pr"
    for seq, n, level in (("a", 1, 51), ("b", 3, 25.5)):
        (gt / seq).mkdir(parents=True)
        (pr / seq).mkdir(parents=True)
        for i in range(n):
            cv2.imwrite(str(gt / seq / f"{i:06d}.png"), np.zeros((16, 16, 3), np.uint8))
            cv2.imwrite(str(pr / seq / f"{i:06d}.png"),
                        np.full((16, 16, 3), round(level), np.uint8))
    pa = 10 * np.log10(1 / (51 / 255) ** 2)
    pb = 10 * np.log10(1 / (26 / 255) ** 2)  # 25.5 rounds to 26
    out = tmp_path / "res"
    for mode, want in (("per_sample", (pa + 3 * pb) / 4), ("per_sequence", (pa + pb) / 2)):
        assert cli_main(["eval", "vfi", "--out", str(out), "--name", mode, "--pred", str(pr),
                         "--gt", str(gt), "--average", mode]) == 0
        r = _doc(out / f"{mode}.json")["result"]
        assert r["average"] == mode and r["n_sequences"] == 2 and r["n_frames"] == 4
        assert abs(r["psnr_db"] - want) < 1e-9
        assert set(r["per_frame"]) == {"a/000000", "b/000000", "b/000001", "b/000002"}
    # a predicted frame of another size: one line naming both files
    cv2.imwrite(str(pr / "b" / "000001.png"), np.zeros((8, 16, 3), np.uint8))
    assert cli_main(["eval", "vfi", "--out", str(out), "--pred", str(pr), "--gt", str(gt)]) == 1


@pytest.mark.slow
def test_vfi_lpips_and_fid_with_local_weights(tmp_path):
    import torch

    from teto_ros.eval.vfi import _ALEX_CONVS, _inception_modules

    g = torch.Generator().manual_seed(0)
    bb = {}
    for idx, cin, cout, k, _, _ in _ALEX_CONVS:
        bb[f"features.{idx}.weight"] = torch.randn(cout, cin, k, k, generator=g) * 0.05
        bb[f"features.{idx}.bias"] = torch.zeros(cout)
    heads = {f"lin{j}.model.1.weight": torch.rand(1, c[2], 1, 1, generator=g)
             for j, c in enumerate(_ALEX_CONVS)}
    torch.save(bb, tmp_path / "alexnet.pth")
    torch.save(heads, tmp_path / "alex.pth")
    torch.save(_inception_modules()().state_dict(), tmp_path / "inception.pth")
    gt, same, other = tmp_path / "gt", tmp_path / "same", tmp_path / "other"
    rng = np.random.default_rng(0)
    for d in (gt, same, other):
        d.mkdir()
    for i in range(3):
        img = rng.integers(0, 256, (64, 64, 3)).astype(np.uint8)
        cv2.imwrite(str(gt / f"{i:06d}.png"), img)
        cv2.imwrite(str(same / f"{i:06d}.png"), img)
        cv2.imwrite(str(other / f"{i:06d}.png"), 255 - img)
    w = ["--lpips-backbone", str(tmp_path / "alexnet.pth"), "--lpips-heads",
         str(tmp_path / "alex.pth"), "--fid-weights", str(tmp_path / "inception.pth")]
    out = tmp_path / "res"
    for name, pred in (("same", same), ("other", other)):
        assert cli_main(["eval", "vfi", "--out", str(out), "--name", name, "--pred", str(pred),
                         "--gt", str(gt), *w]) == 0
    r_same, r_other = (_doc(out / f"{n}.json")["result"] for n in ("same", "other"))
    assert r_same["lpips"] == 0.0 and abs(r_same["fid"]) < 1e-3
    # random Inception weights: FID is only checked to be computed (values: metric tests)
    assert r_other["lpips"] > 0 and np.isfinite(r_other["fid"]) and r_other["fid"] >= 0
    assert "LPIPS" in (out / "same.md").read_text()
    # one of the two LPIPS files alone is refused in one line
    assert cli_main(["eval", "vfi", "--out", str(out), "--pred", str(same), "--gt", str(gt),
                     "--lpips-backbone", str(tmp_path / "alexnet.pth")]) == 1


def test_report_anchors_are_githubs():
    from teto_ros.eval.results import _anchor

    assert _anchor("Optical flow (EPE / 1PE / 2PE / 3PE / AE)") == \
        "optical-flow-epe--1pe--2pe--3pe--ae"
    assert _anchor("Inter-event intervals: real vs simulated") == \
        "inter-event-intervals-real-vs-simulated"
