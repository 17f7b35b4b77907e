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

__all__ = ["PendingFile", "abort_outputs", "atomic_file", "close_outputs", "make_temp_dir",
           "remove_stale_temps", "temp_prefix"]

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


def close_outputs(keep: bool, *outputs) -> list:
    """Finish the outputs of a command: close every opened one (its file moved into place)
    when ``keep``, else abort them all (:func:`abort_outputs`).

    Args:
        keep: whether there is something to write (e.g. at least one output was made).
        *outputs: writers with ``close()`` and ``abort()``; None where one was not opened.

    Returns:
        What each ``close()`` returned (its path), None for those not opened or aborted.
    """
    if not keep:
        abort_outputs(*outputs)
        return [None] * len(outputs)
    return [None if out is None else out.close() for out in outputs]


class PendingFile:
    """An output file (a video) encoded into a temporary beside ``path``
    (``<stem>.tmp-XXXX<suffix>``: encoders pick the format by the suffix), moved into place
    by :meth:`close`; :meth:`abort` or a close before the first frame leaves no file.

    Subclasses open their encoder on the first frame and define :meth:`_opened`,
    :meth:`_finish` (flush and close it) and, where closing differs, :meth:`_release`.

    Args:
        path: the file to write; its folder must exist.
        suffix: the temporary's suffix (e.g. ``".mp4"``).
    """

    def __init__(self, path, suffix: str = "") -> None:
        self.path = Path(path)
        fd, tmp = tempfile.mkstemp(prefix=self.path.stem + ".tmp-", suffix=suffix,
                                   dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)

    def _opened(self) -> bool:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        self._finish()

    def close(self) -> Path | None:
        """Finish the file and move it into place.

        Returns:
            The path written, or None (and no file) when nothing was added.
        """
        if not self._opened():
            self._tmp.unlink(missing_ok=True)
            return None
        self._finish()
        return put_in_place(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the partial file (the encoder closed first)."""
        try:
            if self._opened():
                self._release()
        finally:
            self._tmp.unlink(missing_ok=True)
