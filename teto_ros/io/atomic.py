"""Atomic writes: write into a temporary beside the target, then ``os.replace``.

Temporaries are named ``<name>.tmp-<pid>-XXXX`` (files: ``.<name>.tmp-<pid>-XXXX.tmp``), so a
later writer of the same target can tell a live writer's temporary from one left behind by a
process that was killed (SIGKILL, power loss): :func:`remove_stale_temps` deletes the latter,
and every writer here calls it before it starts.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

__all__ = ["atomic_file", "make_temp_dir", "remove_stale_temps", "temp_prefix"]

#: temporaries in the old format (no pid) are removed once they are this old
LEGACY_STALE_S = 3600.0


def temp_prefix(path) -> str:
    """The prefix of this process's temporaries for target ``path``.

    Args:
        path: the target file or directory.

    Returns:
        ``<name>.tmp-<pid>-``.
    """
    return f"{Path(path).name}.tmp-{os.getpid()}-"


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def remove_stale_temps(path) -> list[Path]:
    """Delete the temporaries of ``path`` that no live process is writing.

    A temporary ``[.]<name>.tmp-<pid>-...`` is stale when process ``pid`` no longer exists;
    one in the old format (``<name>.tmp-XXXX``, no pid) when it is older than
    :data:`LEGACY_STALE_S`.

    Args:
        path: the target file or directory whose temporaries to look for.

    Returns:
        The paths removed.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        return []
    pat = re.compile(r"^\.?" + re.escape(path.name) + r"\.tmp-(?:(\d+)-)?[^/]*$")
    removed = []
    now = time.time()
    for p in parent.iterdir():
        m = pat.match(p.name)
        if m is None:
            continue
        try:
            if m.group(1) is not None:
                stale = not _alive(int(m.group(1)))
            else:
                stale = now - p.lstat().st_mtime > LEGACY_STALE_S
            if not stale:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError:
            continue  # removed meanwhile, or not ours to remove
    return removed


def make_temp_dir(path) -> Path:
    """A fresh temporary directory beside ``path`` (stale ones removed first).

    Args:
        path: the target the directory's content will be renamed to.

    Returns:
        The new directory ``<name>.tmp-<pid>-XXXX``.
    """
    path = Path(path)
    remove_stale_temps(path)
    return Path(tempfile.mkdtemp(prefix=temp_prefix(path), dir=path.parent))


def put_in_place(tmp, path, perms: int = 0o644) -> Path:
    """Give a finished temporary file (in the target's directory) its permission bits and
    rename it onto ``path`` (atomic: readers see the old file or the whole new one).

    Args:
        tmp: the temporary file.
        path: the target.
        perms: the file's permission bits.

    Returns:
        ``path``.
    """
    os.chmod(tmp, perms)
    os.replace(tmp, path)
    return Path(path)


@contextlib.contextmanager
def atomic_file(path, mode: str = "wb", perms: int = 0o644):
    """``with atomic_file(p) as f: ...`` writes ``p`` completely or not at all.

    The temporary file lives in the target's directory (created if missing), so the final
    ``os.replace`` is atomic; on any exception it is removed and the target is untouched.
    Temporaries of ``p`` left by killed processes are removed first.

    Args:
        path: the target file.
        mode: ``open`` mode ("wb" or "w").
        perms: the file's permission bits.

    Yields:
        The open temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    fd, tmp = tempfile.mkstemp(prefix="." + temp_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        put_in_place(tmp, path, perms)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def abort_outputs(*outputs) -> None:
    """Abort every output that was opened, so that no half-written file is left in place.

    Args:
        *outputs: writers with an ``abort()`` (a bag, a video, ...; their temporaries are
            removed); None where one was not opened.
    """
    for out in outputs:
        if out is not None:
            out.abort()
