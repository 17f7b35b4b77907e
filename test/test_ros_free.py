"""The core is ROS-free: every teto_ros module outside ``teto_ros.nodes`` imports without rclpy.

In a fresh interpreter: import all of them (``pkgutil.walk_packages``), then ``rclpy`` must not
be in ``sys.modules`` (a lazy import inside a function is not caught here; the architecture
forbids those too: ``bench/live`` reaches DDS through ``nodes/live_harness``).
"""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PROBE = r"""
import importlib, json, pkgutil, sys
import teto_ros
names, failed = [], {}
for info in pkgutil.walk_packages(teto_ros.__path__, "teto_ros."):
    if (info.name == "teto_ros.nodes" or info.name.startswith("teto_ros.nodes.")
            or info.name.endswith(".__main__")):  # __main__ runs the CLI
        continue
    try:
        importlib.import_module(info.name)
        names.append(info.name)
    except ModuleNotFoundError as exc:  # an optional third-party package of this module
        if (exc.name or "").startswith("teto_ros"):
            raise
        failed[info.name] = str(exc)
ros = sorted(m for m in sys.modules if m == "rclpy" or m.startswith("rclpy."))
print(json.dumps({"imported": names, "optional_missing": failed, "rclpy": ros}))
"""


def test_no_core_module_imports_rclpy():
    proc = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads(proc.stdout.strip().splitlines()[-1])
    assert rep["rclpy"] == [], f"rclpy imported by a core module: {rep['rclpy']}"
    imported = set(rep["imported"])
    # the packages that hold the contract, the pipeline and the benches were all imported
    for name in ("teto_ros.contract.params", "teto_ros.motion.pipeline", "teto_ros.bench.live",
                 "teto_ros.commands.track", "teto_ros.io.bags", "teto_ros.events.lazy_kernels"):
        assert name in imported, (name, rep["optional_missing"].get(name))
    assert len(imported) > 100
