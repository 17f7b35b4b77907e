"""Every ``teto`` command stops cleanly on SIGINT, a double SIGINT and SIGTERM (issue 10,
"clean stops for every node and command"): exit 0, one line on stderr, no traceback, no
partial output at an output path, no temporary left behind. ``teto track`` / ``interpolate``
have their own test (``test_cli_signals.py``: the outputs completed are written)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from teto_ros.cli import Interrupted, StopRequest

from support.train import TINY_MODEL


def test_stop_request_unwinds_outside_polled_sections_and_flags_inside():
    stop = StopRequest(polled=False)
    with stop.polled():  # inside: only recorded, the command checks between units of work
        stop.on_signal(signal.SIGTERM)
        stop.on_signal(signal.SIGINT)  # more signals change nothing
        assert stop.requested and stop.name == "SIGTERM"
    stop = StopRequest(polled=False)
    with pytest.raises(Interrupted) as exc:  # outside: unwinds at once
        stop.on_signal(signal.SIGINT)
    assert exc.value.signum == signal.SIGINT
    stop.on_signal(signal.SIGTERM)  # a second one raises nothing
    assert stop.name == "SIGINT"


_SWALLOWED = """
import ctypes, signal, time
from teto_ros.cli import Interrupted, StopRequest
from teto_ros.runtime import redeliver_swallowed_interrupts
redeliver_swallowed_interrupts()
stop = StopRequest(polled=False)
signal.signal(signal.SIGTERM, stop.on_signal)
def callback():  # the handler runs, and raises, inside a ctypes callback (as in numba's JIT)
    signal.raise_signal(signal.SIGTERM)
    sum(range(1000))
try:
    ctypes.CFUNCTYPE(None)(callback)()
    for _ in range(500):
        time.sleep(0.002)
    print("lost")
except Interrupted as exc:
    print("unwound", int(exc.signum))
"""


def test_an_interrupt_swallowed_in_a_callback_is_delivered_again(repo_root):
    r = subprocess.run([sys.executable, "-c", _SWALLOWED], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(repo_root)}, timeout=60)
    assert r.stdout.split() == ["unwound", str(int(signal.SIGTERM))], (r.stdout, r.stderr)
    assert r.stderr == ""  # no "Exception ignored in ... KeyboardInterrupt" traceback


def _train_config(tmp_path) -> list[str]:
    cfg = {
        "model": {**TINY_MODEL, "input_size": [64, 64]},
        "data": {"kind": "synthetic", "length": 8, "T": 4, "crop_hw": [64, 64], "bins": 4},
        "teacher": {"name": "synthetic"},
        "loss": {"queries": 64},
        "optim": {"lr": 1e-3, "warmup_steps": 1},
        "train": {"steps": 100_000, "batch_size": 1, "out_dir": str(tmp_path / "run"),
                  "checkpoint_every": 100_000, "log_every": 1, "threads": 1,
                  "progress": False, "tensorboard": False},
    }
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    return ["train", str(tmp_path / "cfg.yaml")]


def _train_steps(tmp_path) -> int:
    log = tmp_path / "run" / "log.jsonl"
    if not log.is_file():
        return 0
    return sum('"kind": "train"' in ln for ln in log.read_text().splitlines())


# (command, how to tell it is in the middle of its work, the signals and where they go)
CASES = {
    # SIGTERM while the bag is being written (its temporary exists): no bag, no temporary
    "simulate": (lambda t: ["simulate", "--out", str(t / "bag"), "--duration", "1", "--width",
                            "128", "--height", "96", "--packet-us", "20", "--no-progress"],
                 lambda t: any(t.glob("bag.tmp-*")), ("SIGTERM", "pid")),
    # Ctrl-C in a terminal (the process group) while scenes are simulated: completed scenes
    # stay (rerunning continues), the half-written one goes
    "simulate --corpus": (lambda t: ["simulate", "--corpus", "50", "--out", str(t / "corpus"),
                                     "--width", "64", "--height", "48", "--corpus-frames", "4",
                                     "--no-progress", "--no-bag"],
                          lambda t: (t / "corpus" / "manifest.json").is_file(),
                          ("SIGINT", "group")),
    # ros2 launch's double SIGINT while the simulator runs: no result files
    "eval track": (lambda t: ["eval", "track", "--out", str(t / "res"), "--size", "96x64",
                              "--duration", "30"],
                   lambda t: time.sleep(6.0) is None, ("SIGINT", "SIGINT", "pid")),
    # SIGTERM mid-training: the step at hand finishes, its checkpoint + resume state are kept
    "train": (_train_config, lambda t: _train_steps(t) >= 2, ("SIGTERM", "pid")),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_command_stops_cleanly_on_signals(name, tmp_path, repo_root):
    argv_of, busy, how = CASES[name]
    *sigs, where = how
    argv = argv_of(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(repo_root)}
    p = subprocess.Popen([sys.executable, "-m", "teto_ros", *argv], cwd=tmp_path, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        t_end = time.monotonic() + 240
        while time.monotonic() < t_end and p.poll() is None and not busy(tmp_path):
            time.sleep(0.02)
        assert p.poll() is None, p.communicate()
        for s in sigs:
            sig = signal.Signals[s]
            os.killpg(p.pid, sig) if where == "group" else p.send_signal(sig)
            time.sleep(0.02)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"teto {argv[0]}: interrupted by {sigs[0]}"), lines
    assert out == ""  # no summary of a result that was not made
    names = sorted(q.name for q in tmp_path.iterdir())
    assert not [n for n in names if ".tmp-" in n or n.startswith(".")], names
    if name == "simulate":
        assert names == [], names
    elif name == "simulate --corpus":
        corpus = tmp_path / "corpus"
        manifest = json.loads((corpus / "manifest.json").read_text())
        done = sorted(s["path"] for s in manifest["scenes"])
        assert 0 < len(done) < 50
        # every folder is a completed scene of the manifest, nothing half-written or hidden
        assert sorted(q.name for q in corpus.iterdir()) == sorted(done + ["manifest.json"])
    elif name == "eval track":
        assert names == [] or not any((tmp_path / "res").glob("*.json")), names
    else:
        from teto_ros.io.weights import load_weights_only
        from teto_ros.models.checkpoint import load_teto_checkpoint

        run = tmp_path / "run"
        recs = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
        stop = recs[-1]
        assert stop["kind"] == "interrupted" and stop["signal"] == "SIGTERM" and stop["saved"]
        n = stop["step"]
        assert n == sum(r["kind"] == "train" for r in recs) >= 2
        assert f"interrupted by SIGTERM at step {n}/100000; " in lines[0]
        assert load_weights_only(run / "resume.pt")["step"] == n
        assert load_teto_checkpoint(run / "last.pt").config.extra["train"]["step"] == n
        assert sorted(q.name for q in run.iterdir()) == ["checkpoints", "last.pt", "log.jsonl",
                                                         "resume.pt"]
