"""teto_ros.runtime: malloc keeps freed memory (no page faults for reused multi-MB buffers) and
the estimator process's OpenCV threads. Each case runs in a fresh interpreter: the settings
are per process and must be made before the buffers exist."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# three 4 MB buffers made, touched and freed per round: the per-output pattern of the node
# (flow, images, messages); the page faults of 30 rounds after one warm-up round
_FAULTS = """
import json, os, resource, sys
import numpy as np
from teto_ros import runtime
res = runtime.keep_freed_memory() if sys.argv[1] == "keep" else (False, "")
def once():
    a = [np.ones(1 << 20, np.float32) for _ in range(3)]
    del a
once()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(30):
    once()
print(json.dumps({"applied": res[0], "line": res[1],
                  "faults": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 30,
                  "env": {k: os.environ.get(k)
                          for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")}}))
"""


def _run(code: str, *args: str, env: dict | None = None) -> dict:
    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")
            and k != "TETO_CV_THREADS"}
    base["PYTHONPATH"] = str(ROOT) + os.pathsep + base.get("PYTHONPATH", "")
    base.update(env or {})
    out = subprocess.run([sys.executable, "-c", code, *args], env=base, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _glibc() -> bool:
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").mallopt  # noqa: B018
    except (OSError, AttributeError):
        return False
    return True


@pytest.mark.skipif(not _glibc(), reason="keep_freed_memory sets glibc malloc options; this libc "
                                         "is not glibc")
def test_keep_freed_memory_reuses_freed_buffers_without_page_faults():
    kept = _run(_FAULTS, "keep")
    default = _run(_FAULTS, "default")
    assert kept["applied"] and "32 MB" in kept["line"] and "512 MB" in kept["line"]
    # exported for child processes (the estimator process starts with the same settings)
    assert kept["env"] == {"MALLOC_MMAP_THRESHOLD_": str(32 << 20),
                           "MALLOC_TRIM_THRESHOLD_": str(512 << 20)}
    # 12 MB per round: ~3000 pages (fewer with huge pages) are faulted in again with glibc's
    # defaults here, none once freed memory is kept
    assert kept["faults"] < 8, kept
    assert default["faults"] > 20 * max(kept["faults"], 1.0), (kept, default)


@pytest.mark.skipif(not _glibc(), reason="keep_freed_memory sets glibc malloc options; this libc "
                                         "is not glibc")
def test_keep_freed_memory_keeps_the_users_values_and_names_a_bad_one():
    mine = _run(_FAULTS, "keep", env={"MALLOC_TRIM_THRESHOLD_": str(64 << 20)})
    assert mine["applied"] and mine["env"]["MALLOC_TRIM_THRESHOLD_"] == str(64 << 20)
    assert "trim_threshold 64 MB" in mine["line"]
    bad = _run(_FAULTS, "keep", env={"MALLOC_MMAP_THRESHOLD_": "lots"})
    assert not bad["applied"] and "MALLOC_MMAP_THRESHOLD_='lots' is not an integer" in bad["line"]


def test_cv_threads_from_the_environment():
    code = ("import json, cv2\nfrom teto_ros import runtime\nn = "
            "runtime.apply_cv_threads_env()\nprint(json.dumps({'n': n, 'cv': "
            "cv2.getNumThreads()}))")
    assert _run(code, env={"TETO_CV_THREADS": "1"}) == {"n": 1, "cv": 1}
    unset = _run(code)
    assert unset["n"] is None and unset["cv"] >= 1
    bad = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(ROOT), "TETO_CV_THREADS": "-2"})
    assert (bad.returncode != 0
            and "TETO_CV_THREADS must be an integer >= 0, got '-2'" in bad.stderr)
