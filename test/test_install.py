"""Install test: what ``colcon build`` puts into a prefix, and what ``ros2 run`` relies on.

teto_ros is built with colcon into a temporary prefix (the set-up's install/ is only used
for the message packages it depends on). Then:

- teto_ros is in the ament index of that prefix and resolves like ``ros2 run`` does;
- ``lib/teto_ros/<exe>`` exists and is executable for every console script in setup.py;
- ``share/teto_ros`` holds package.xml and every config/*.yaml, config/*.xml and launch/*.py;
- the installed ``teto`` runs and imports the INSTALLED package;
- every node executable starts (appears in the ROS graph) and exits 0 on SIGINT.

Also checks the ros_deps message definitions against the field list of event_formats.md
and the COLCON_IGNORE layout (a workspace crawl sees teto_ros only).

Skipped as a whole when rclpy or colcon is not importable (run ``make test``, which
sources install/teto_env.sh).
"""

from __future__ import annotations

import ast
import importlib.util
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

if importlib.util.find_spec("rclpy") is None:
    pytest.skip("rclpy is not importable: run `make test` (it sources install/teto_env.sh)",
                allow_module_level=True)
if importlib.util.find_spec("colcon_core") is None:
    pytest.skip("colcon is not importable: run scripts/setup.sh (installs requirements-ros.txt)",
                allow_module_level=True)

COLCON = shutil.which(
    "colcon", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
if COLCON is None:
    pytest.skip("the colcon executable is not on PATH nor beside the interpreter",
                allow_module_level=True)

PYVER = f"python{sys.version_info[0]}.{sys.version_info[1]}"
MSG_PACKAGES = ("event_camera_msgs", "event_array_msgs", "dvs_msgs", "prophesee_event_msgs")
NODE_START_TIMEOUT_S = 60.0  # torch imports on 2 shared cores can be slow
# the node joins its worker, publisher and estimator process (5 s each at most)
NODE_STOP_TIMEOUT_S = 30.0


def console_scripts() -> dict[str, str]:
    """name -> 'module:function' from setup.py's console_scripts (parsed, not executed)."""
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    entries = ast.literal_eval(value)
                    out = {}
                    for entry in entries:
                        name, target = (s.strip() for s in entry.split("=", 1))
                        out[name] = target
                    return out
    raise AssertionError("setup.py has no console_scripts entry point list")


def _prepend(env: dict, var: str, *paths: Path) -> None:
    parts = [str(p) for p in paths] + [p for p in env.get(var, "").split(os.pathsep) if p]
    env[var] = os.pathsep.join(parts)


def _colcon(args: list[str], cwd: Path, env: dict) -> None:
    proc = subprocess.run(
        [COLCON, "--log-base", str(cwd / "log"), *args],
        cwd=cwd, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, (f"colcon {' '.join(args)} failed:\n{proc.stdout[-4000:]}\n"
                                  f"{proc.stderr[-4000:]}")


@pytest.fixture(scope="session")
def built(tmp_path_factory):
    """Build teto_ros (and, only if no install provides them,
    the message packages) into a temp prefix.

    Returns (prefix, env) where env runs things from that prefix first.
    """
    work = tmp_path_factory.mktemp("colcon")
    prefix = work / "install"
    venv = Path(sys.prefix)
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    _prepend(env, "PATH", venv / "bin")
    _prepend(env, "AMENT_PREFIX_PATH", venv)
    _prepend(env, "CMAKE_PREFIX_PATH", venv)
    # The message packages: from the environment (a sourced teto_env.sh or a system ROS),
    # else from the set-up's install/, else built here from ros_deps (slow path).
    have_msgs = importlib.util.find_spec("event_camera_msgs") is not None
    setup_install = REPO / "install"
    if not have_msgs and (setup_install / "share" / "event_camera_msgs" / "package.xml").is_file():
        for var in ("AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
            _prepend(env, var, setup_install)
        _prepend(env, "PYTHONPATH", setup_install / "lib" / PYVER / "site-packages")
        _prepend(env, "LD_LIBRARY_PATH", setup_install / "lib")
        have_msgs = True
    common = ["build", "--merge-install", "--build-base", str(work / "build"), "--install-base",
              str(prefix)]
    if not have_msgs:
        _colcon(common + ["--paths", *(str(REPO / "ros_deps" / p) for p in MSG_PACKAGES),
                          "--cmake-args", "-DBUILD_TESTING=OFF",
                          f"-DPython3_EXECUTABLE={sys.executable}"],
                work, env)
    _colcon(common + ["--paths", str(REPO)], work, env)
    for var in ("AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        _prepend(env, var, prefix)
    _prepend(env, "PYTHONPATH", prefix / "lib" / PYVER / "site-packages")
    _prepend(env, "LD_LIBRARY_PATH", prefix / "lib")
    _prepend(env, "PATH", prefix / "lib" / "teto_ros")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return prefix, env


def test_setup_py_declares_the_three_executables():
    assert console_scripts() == {
        "tracker_node": "teto_ros.nodes.entry:tracker_node",
        "bag_player": "teto_ros.nodes.entry:bag_player",
        "interpolation_node": "teto_ros.nodes.entry:interpolation_node",
        "teto": "teto_ros.cli:main",
    }


def test_package_xml_is_format_3_with_the_runtime_dependencies():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    pkg.validate()
    assert (pkg.name, pkg.package_format, pkg.version) == ("teto_ros", 3, "0.1.0")
    assert [e.content for e in pkg.exports if e.tagname == "build_type"] == ["ament_python"]
    exec_deps = {d.name for d in pkg.exec_depends}
    for name in ("rclpy", "std_msgs", "sensor_msgs", "visualization_msgs", "diagnostic_msgs",
                 "builtin_interfaces", "event_camera_msgs", "python3-numpy", "python3-scipy",
                 "python3-yaml"):
        assert name in exec_deps, f"package.xml lacks <exec_depend>{name}</exec_depend>"
    from teto_ros import __version__

    assert __version__ == pkg.version
    for name in MSG_PACKAGES:
        dep = parse_package(str(REPO / "ros_deps" / name / "package.xml"))
        dep.validate()
        assert (dep.name == name and "rosidl_interface_packages" in [
            g.name for g in dep.member_of_groups])


@pytest.mark.ros
def test_ament_index_marker(built):
    prefix, _ = built
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "teto_ros"
    assert marker.is_file(), f"{marker} missing: ros2 run cannot find teto_ros"


@pytest.mark.ros
def test_ros2_run_lookup_resolves_to_the_temp_prefix(built, monkeypatch):
    prefix, env = built
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    monkeypatch.setenv("AMENT_PREFIX_PATH", env["AMENT_PREFIX_PATH"])
    assert Path(get_package_prefix("teto_ros")) == prefix
    assert Path(get_package_share_directory("teto_ros")) == prefix / "share" / "teto_ros"


@pytest.mark.ros
@pytest.mark.parametrize("exe", sorted(console_scripts()))
def test_executables_in_lib_pkg(built, exe):
    prefix, _ = built
    path = prefix / "lib" / "teto_ros" / exe
    assert path.is_file(), f"{path} missing: `ros2 run teto_ros {exe}` would fail"
    assert os.access(path, os.X_OK), f"{path} is not executable"
    shebang = path.read_text().splitlines()[0]
    assert shebang.startswith("#!"), f"{path} has no shebang"
    interpreter = shebang[2:].strip().split()[0]
    assert Path(interpreter).exists(), f"{path}: shebang interpreter {interpreter} does not exist"
    assert not (prefix / "bin" / exe).exists(), (
        f"{exe} was installed into bin/ instead of lib/teto_ros (setup.cfg)")


@pytest.mark.ros
def test_share_has_package_xml_config_and_launch(built):
    prefix, _ = built
    share = prefix / "share" / "teto_ros"
    assert (share / "package.xml").read_bytes() == (REPO / "package.xml").read_bytes()
    # (config/*.xml: the launch files' default dds_profile is the installed fastdds_shm.xml)
    for sub, pattern in (("config", "*.yaml"), ("config", "*.xml"), ("launch", "*.py")):
        expected = sorted(p.name for p in (REPO / sub).glob(pattern))
        got = sorted(p.name for p in (share / sub).glob(pattern)) if (share / sub).is_dir() else []
        assert got == expected, f"share/teto_ros/{sub}: installed {got}, sources have {expected}"
        for name in expected:
            assert (share / sub / name).read_bytes() == (REPO / sub / name).read_bytes()
    # bundled sample bags: the whole tree under share/teto_ros/bags
    expected_bags = sorted(str(p.relative_to(REPO / "bags")) for p in (REPO / "bags").rglob("*")
                           if p.is_file() and not p.name.startswith(".")) \
        if (REPO / "bags").is_dir() else []
    got_bags = sorted(str(p.relative_to(share / "bags")) for p in (share / "bags").rglob("*")
                      if p.is_file()) if (share / "bags").is_dir() else []
    assert got_bags == expected_bags


@pytest.mark.ros
def test_tests_are_not_installed(built):
    prefix, _ = built
    site = prefix / "lib" / PYVER / "site-packages"
    assert (site / "teto_ros" / "__init__.py").is_file()
    assert not (site / "test").exists(), "test/ was installed as a package"
    assert not (site / "ros_deps").exists()


@pytest.mark.ros
def test_installed_teto_runs_from_the_installed_package(built, tmp_path):
    prefix, env = built
    exe = prefix / "lib" / "teto_ros" / "teto"
    out = subprocess.run([str(exe), "--version"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    from teto_ros import __version__

    assert out.stdout.strip() == f"teto_ros {__version__}"
    where = subprocess.run(
        [sys.executable, "-c", "import teto_ros; print(teto_ros.__file__)"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(prefix), where.stdout


def _graph_nodes(domain_id: int, timeout_s: float, proc: subprocess.Popen) -> set[str]:
    """Node names other than the probe seen on domain_id
    within timeout_s (stops early if proc dies)."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    try:
        probe = rclpy.create_node("teto_install_probe", context=ctx)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and proc.poll() is None:
                names = {n for n in probe.get_node_names() if n != "teto_install_probe"}
                if names:
                    return names
                time.sleep(0.2)
            return set()
        finally:
            probe.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def _tiny_event_bag(path: Path) -> Path:
    """A 3-message rosbag2 (sqlite3) with event_camera_msgs/EventPacket on /event_camera/events."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from teto_ros.io.typestore import EVENT_PACKET_MSG

    name = "event_camera_msgs/msg/EventPacket"
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(EVENT_PACKET_MSG, name))
    Packet, Header = ts.types[name], ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    import numpy as np

    with Writer(path, version=9) as writer:
        conn = writer.add_connection("/event_camera/events", name, typestore=ts)
        for i in range(3):
            t_ns = 1_000_000_000 + i * 1_000_000
            msg = Packet(header=Header(stamp=Time(sec=1, nanosec=i * 1_000_000), frame_id="cam"),
                         height=480,
                         width=640, seq=i, time_base=0, encoding="evt3", is_bigendian=False,
                         events=np.zeros(8, dtype=np.uint8))
            writer.write(conn, t_ns, ts.serialize_cdr(msg, name))
    return path


def _node_args(exe: str, tmp_path: Path) -> list[str]:
    """Command-line arguments a node needs to start at all (bag_player needs a bag)."""
    if exe == "bag_player":
        bag = _tiny_event_bag(tmp_path / "tiny_bag")
        return ["--ros-args", "-p", f"bag:={bag}", "-p", "loop:=true"]
    return []


NODE_EXES = sorted(n for n, target in console_scripts().items()
                   if target.startswith("teto_ros.nodes."))


@pytest.mark.ros
@pytest.mark.parametrize("exe", NODE_EXES)
def test_node_starts_and_stops_cleanly_on_sigint(built, exe, tmp_path):
    prefix, env = built
    module = console_scripts()[exe].split(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} does not exist yet (the node is written in another part of the "
                    "project)")
    env = dict(env)
    domain_id = random.Random(f"{os.getpid()}-{exe}").randint(30, 99)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    log_path = tmp_path / f"{exe}.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [str(prefix / "lib" / "teto_ros" / exe), *_node_args(exe, tmp_path)], cwd=tmp_path,
            env=env,
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        )
        try:
            names = _graph_nodes(domain_id, NODE_START_TIMEOUT_S, proc)
            assert proc.poll() is None, (
                f"{exe} exited by itself with {proc.returncode} before "
                f"SIGINT:\n{log_path.read_text()[-4000:]}"
            )
            assert names, f"{exe} did not appear in the ROS graph within {NODE_START_TIMEOUT_S} s"
            proc.send_signal(signal.SIGINT)
            try:
                rc = proc.wait(timeout=NODE_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{exe} did not exit within {NODE_STOP_TIMEOUT_S} s of SIGINT")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert rc == 0, f"{exe} exited {rc} on SIGINT:\n{log_path.read_text()[-4000:]}"


# --- message definitions and the COLCON_IGNORE layout --------------------------------------


EVENT_PACKET_FIELDS = {
    "header": "std_msgs/Header",
    "height": "uint32",
    "width": "uint32",
    "seq": "uint64",
    "time_base": "uint64",
    "encoding": "string",
    "is_bigendian": "boolean",
    "events": "sequence<uint8>",
}


def _run_checks(built, tmp_path, code: str) -> None:
    """Run check code in a fresh interpreter with the build's environment (the message
    packages' libraries must be on LD_LIBRARY_PATH when the process starts)."""
    _, env = built
    script = tmp_path / "checks.py"
    script.write_text(textwrap.dedent(code) + "\nprint('checks-ok')\n")
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                         capture_output=True, text=True,
                         timeout=120)
    assert (out.returncode == 0 and out.stdout.splitlines()[-1:] == [
        "checks-ok"]), out.stdout + out.stderr


def test_message_fields_match_event_formats(built, tmp_path):
    _run_checks(built, tmp_path, f"""
        import dvs_msgs.msg as dvs, event_array_msgs.msg as eam, event_camera_msgs.msg as ecm
        import prophesee_event_msgs.msg as pem
        fields = {EVENT_PACKET_FIELDS!r}
        got = ecm.EventPacket.get_fields_and_field_types()
        assert got == fields, got
        got = eam.EventArray.get_fields_and_field_types()
        assert got == fields, got
        event = {{"x": "uint16", "y": "uint16", "ts": "builtin_interfaces/Time",
                  "polarity": "boolean"}}
        array = {{"header": "std_msgs/Header", "height": "uint32", "width": "uint32"}}
        for mod, pkg in ((dvs, "dvs_msgs"), (pem, "prophesee_event_msgs")):
            assert mod.Event.get_fields_and_field_types() == event, pkg
            want = {{**array, "events": f"sequence<{{pkg}}/Event>"}}
            assert mod.EventArray.get_fields_and_field_types() == want, pkg
    """)


def test_event_packet_cdr_round_trip(built, tmp_path):
    _run_checks(built, tmp_path, """
        import importlib.util
        from event_camera_msgs.msg import EventPacket
        from rclpy.serialization import deserialize_message, serialize_message

        msg = EventPacket()
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1700000000, 123456789
        msg.header.frame_id = "cam"
        msg.height, msg.width, msg.seq, msg.time_base = 720, 1280, 2**40 + 3, 2**63 + 5
        msg.encoding, msg.is_bigendian = "evt3", False
        payload = bytes(range(256)) * 3
        msg.events = payload
        raw = serialize_message(msg)
        # CDR header (4) + stamp (8) + frame_id (4 + 4 incl. NUL) + h, w (8) + seq, time_base (16)
        # + encoding (4 + 5 incl. NUL) + bool (1) + pad to 4 (2) + uint8[] (4 + 768)
        assert len(raw) == 4 + 8 + 8 + 8 + 16 + (4 + 5) + 1 + 2 + 4 + len(payload), len(raw)
        back = deserialize_message(raw, EventPacket)
        assert bytes(back.events) == payload
        assert (back.height, back.width, back.seq, back.time_base, back.encoding) == (
            720, 1280, 2**40 + 3, 2**63 + 5, "evt3")
        assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (
            1700000000, 123456789, "cam")
        # the same bytes through the project's rosbags typestore (field-compatible definitions)
        if importlib.util.find_spec("teto_ros.io.typestore") is not None:
            from teto_ros.io.typestore import get_typestore

            typestore = get_typestore()
            for name in ("event_camera_msgs/msg/EventPacket", "event_array_msgs/msg/EventArray"):
                other = typestore.deserialize_cdr(raw, name)
                assert bytes(other.events) == payload, name
                assert (other.height, other.width, other.seq, other.time_base, other.encoding) == (
                    720, 1280, 2**40 + 3, 2**63 + 5, "evt3"), name
    """)


def test_colcon_workspace_crawl_sees_only_teto_ros(tmp_path):
    env = dict(os.environ)
    run = lambda *a: subprocess.run(  # noqa: E731
        [COLCON, "--log-base", os.devnull, "list", "--names-only", *a],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    # the repo cloned into ws/src and crawled: ros_deps/ (COLCON_IGNORE) and .venv must not show up
    crawl = run("--base-paths", str(REPO))
    assert crawl.returncode == 0, crawl.stderr
    assert crawl.stdout.split() == ["teto_ros"]
    assert (REPO / "ros_deps" / "COLCON_IGNORE").is_file()
    # what scripts/setup.sh does: name the interface packages' paths explicitly
    named = run("--paths", *(str(REPO / "ros_deps" / p) for p in MSG_PACKAGES))
    assert named.returncode == 0, named.stderr
    assert sorted(named.stdout.split()) == sorted(MSG_PACKAGES)


def test_ros2_shim_run_and_pkg_resolve_like_ros2(built, tmp_path):
    prefix, env = built
    shim = [sys.executable, str(REPO / "scripts" / "ros2_shim.py")]
    run = lambda *a: subprocess.run([*shim, *a], cwd=tmp_path, env=env,  # noqa: E731
                                    capture_output=True, text=True, timeout=120)
    out = run("pkg", "prefix", "teto_ros")
    assert out.returncode == 0 and Path(out.stdout.strip()) == prefix, out.stderr
    out = run("pkg", "executables", "teto_ros")
    assert out.stdout.split("\n")[:-1] == [f"teto_ros {e}" for e in sorted(console_scripts())]
    from teto_ros import __version__

    out = run("run", "teto_ros", "teto", "--version")
    assert out.returncode == 0 and out.stdout.strip() == f"teto_ros {__version__}", out.stderr
    out = run("run", "teto_ros", "no_such_exe")
    assert (out.returncode == 2
            and "no executable 'no_such_exe' in package 'teto_ros'" in out.stderr)
    out = run("run", "no_such_pkg", "x")
    assert (out.returncode == 2
            and "package 'no_such_pkg' not found in the ament index" in out.stderr)
    out = run("launch", "teto_ros", "tracker.launch.py")
    assert out.returncode == 2 and "needs a real ROS 2 install" in out.stderr


def test_teto_env_sh_from_a_bare_environment(tmp_path):
    """install/teto_env.sh alone (in an `env -i` shell) gives
    rclpy, the messages and the executables."""
    env_sh = REPO / "install" / "teto_env.sh"
    if not env_sh.is_file():
        pytest.skip(f"{env_sh} not generated: run scripts/setup.sh")
    script = f"""
set -eu
. "{env_sh}"
. "{env_sh}"   # sourcing twice adds nothing twice
python -c 'import rclpy; from event_camera_msgs.msg import EventPacket
from dvs_msgs.msg import EventArray; print("import-ok")'
command -v tracker_node bag_player teto
teto --version
echo "PATH=$PATH"
echo "RMW=$RMW_IMPLEMENTATION RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"
"""
    out = subprocess.run(["env", "-i", f"HOME={tmp_path}", "PATH=/usr/bin:/bin", "bash", "-c",
                          script],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert "import-ok" in lines
    install = REPO / "install"
    for exe in ("tracker_node", "bag_player", "teto"):
        assert str(install / "lib" / "teto_ros" / exe) in lines
    path_line = next(line for line in lines if line.startswith("PATH="))
    path = path_line.removeprefix("PATH=").split(":")
    assert len(path) == len(set(path)), f"duplicate PATH entries after sourcing twice: {path}"
    assert "RMW=rmw_fastrtps_cpp RANGE=LOCALHOST" in lines
