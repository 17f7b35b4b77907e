"""A minimal ``ros2`` for machines without a system ROS 2 (ros2cli is not on the package index).

scripts/setup.sh installs it as ``install/bin/ros2`` only when no real ``ros2`` is on PATH.
It does what these verbs do, from the ament index on AMENT_PREFIX_PATH:

    ros2 run PKG EXE [ARGS...]      exec PREFIX/lib/PKG/EXE ARGS...
    ros2 pkg prefix PKG             print PKG's install prefix
    ros2 pkg list                   print the packages in the index
    ros2 pkg executables [PKG]      print "PKG EXE" for the executables in lib/PKG

Anything else exits 2 with a message saying it needs a real ROS 2 install.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

USAGE = __doc__.split("\n\n")[1]


class ShimError(ValueError):
    """A user error: unknown verb, unknown package or executable."""


def _prefixes() -> list[Path]:
    return [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


def _index(prefix: Path) -> Path:
    return prefix / "share" / "ament_index" / "resource_index" / "packages"


def package_prefix(pkg: str) -> Path:
    """The install prefix of a package in the ament index.

    Args:
        pkg: the package name.

    Returns:
        The first prefix of AMENT_PREFIX_PATH that indexes it.

    Raises:
        ShimError: not found.
    """
    for prefix in _prefixes():
        if (_index(prefix) / pkg).is_file():
            return prefix
    raise ShimError(f"package '{pkg}' not found in the ament index "
                    f"(AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r})")


def packages() -> list[str]:
    """The sorted names of every package in the ament index."""
    names: set[str] = set()
    for prefix in _prefixes():
        if _index(prefix).is_dir():
            names.update(p.name for p in _index(prefix).iterdir() if not p.name.startswith("."))
    return sorted(names)


def executables(pkg: str) -> list[str]:
    """The executables a package installs in ``PREFIX/lib/PKG``.

    Args:
        pkg: the package name.

    Returns:
        Their sorted names.
    """
    lib = package_prefix(pkg) / "lib" / pkg
    if not lib.is_dir():
        return []
    return sorted(p.name for p in lib.iterdir() if p.is_file() and os.access(p, os.X_OK))


def main(argv: list[str] | None = None) -> int:
    """``ros2 run`` / ``ros2 pkg`` (module docstring).

    Args:
        argv: the arguments after ``ros2`` (None: ``sys.argv[1:]``).

    Returns:
        The exit code (2 for a user error or a verb that needs a real ROS 2); ``run`` execs.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        if not args or args[0] in ("-h", "--help"):
            print(USAGE)
            return 0 if args else 2
        verb, rest = args[0], args[1:]
        if verb == "run":
            if len(rest) < 2:
                raise ShimError("usage: ros2 run PKG EXE [ARGS...]")
            pkg, exe = rest[0], rest[1]
            path = package_prefix(pkg) / "lib" / pkg / exe
            if not (path.is_file() and os.access(path, os.X_OK)):
                raise ShimError(f"no executable '{exe}' in package '{pkg}' ({path} missing or not "
                                f"executable); found: {', '.join(executables(pkg)) or 'none'}")
            sys.stdout.flush()
            os.execv(str(path), [str(path), *rest[2:]])
        if verb == "pkg" and rest[:1] == ["prefix"] and len(rest) == 2:
            print(package_prefix(rest[1]))
            return 0
        if verb == "pkg" and rest == ["list"]:
            print("\n".join(packages()))
            return 0
        if verb == "pkg" and rest[:1] == ["executables"] and len(rest) <= 2:
            for pkg in rest[1:] or packages():
                for exe in executables(pkg):
                    print(f"{pkg} {exe}")
            return 0
        raise ShimError(f"'ros2 {' '.join(args)}' needs a real ROS 2 install; this shim only has: "
                        "run, pkg prefix, pkg list, pkg executables")
    except ShimError as exc:
        print(f"ros2: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
