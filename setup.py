"""ament_python build of teto_ros (``colcon build`` or ``pip install .``)."""

import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "teto_ros"


def tree_data_files(src: str, dest: str) -> list[tuple[str, list[str]]]:
    """data_files entries installing every file under src (e.g. rosbag2 folders) below dest."""
    out = []
    for dirpath, dirnames, filenames in os.walk(src):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        files = sorted(os.path.join(dirpath, f) for f in filenames if not f.startswith("."))
        if files:
            out.append((os.path.normpath(os.path.join(dest, os.path.relpath(dirpath, src))),
                        files))
    return out


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "ros_deps", "ros_deps.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/config/train", sorted(glob("config/train/*.yaml"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.py"))),
        # small sample bags made by `teto simulate` (share/teto_ros/bags/<bag>/...)
        *tree_data_files("bags", f"share/{PACKAGE}/bags"),
    ],
    # non-Python files inside the package (e.g. default configs, small checkpoints)
    package_data={PACKAGE: ["**/*.yaml", "**/*.json", "**/*.pt", "**/*.npz"]},
    # Runtime Python deps are pinned in requirements.txt (rosdep keys in package.xml);
    # not repeated here so that colcon on a system ROS does not try to pip-resolve them.
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="teto_ros maintainers",
    maintainer_email="teto-ros@example.com",
    description="Live event-camera motion estimation (TETO) for ROS 2.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "tracker_node = teto_ros.nodes.entry:tracker_node",
            "bag_player = teto_ros.nodes.entry:bag_player",
            "interpolation_node = teto_ros.nodes.entry:interpolation_node",
            "teto = teto_ros.cli:main",
        ],
    },
)
