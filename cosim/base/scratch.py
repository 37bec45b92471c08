"""Temporary folders that a later process reclaims when the one that made them was killed.

Each folder holds a lock file that its process keeps locked (``flock``) while it lives; the
kernel releases the lock when the process dies, however it dies (SIGKILL included).  A
process's first folder of a prefix first removes the folders of that prefix whose lock is free
and that are older than a minute (the age keeps a folder that another process has just made,
not yet locked); its later ones do not list the folder again.
Where ``fcntl`` is missing (Windows) the folders are plain temporary folders.
"""

import os
import shutil
import tempfile
import time

try:
    import fcntl
except ImportError:  # Windows: no reclaiming
    fcntl = None

__all__ = ["make_folder", "reclaim", "release"]

_LOCK = ".eps-cosim-owner"
#: How old, s, a folder must be before it may be reclaimed.
MIN_AGE = 60.0
_held = {}  # folder -> its open lock file, for the process's life or until release
_reclaimed = set()  # (prefix, parent) reclaimed once by this process


def reclaim(prefix, parent=None, min_age=MIN_AGE):
    """Remove the folders ``prefix*`` in ``parent`` (default the temporary folder) of dead processes.

    Returns the folders removed.  A folder without a lock file is left alone (not ours, or
    made before this rule).
    """
    if fcntl is None:
        return []
    parent = parent or tempfile.gettempdir()
    removed = []
    try:
        names = [name for name in os.listdir(parent) if name.startswith(prefix)]
    except OSError:
        return []
    now = time.time()
    for name in names:
        folder = os.path.join(parent, name)
        lock = os.path.join(folder, _LOCK)
        try:
            if folder in _held or now - os.stat(folder).st_mtime < min_age:
                continue
            descriptor = os.open(lock, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # its process lives
            os.close(descriptor)
            continue
        try:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
        finally:
            os.close(descriptor)
    return removed


def make_folder(prefix, parent=None):
    """A new temporary folder ``prefix*``, locked by this process; stale ones are reclaimed first, at
    the process's first folder of ``prefix`` in ``parent``."""
    key = (prefix, parent or tempfile.gettempdir())
    if key not in _reclaimed:
        _reclaimed.add(key)
        reclaim(prefix, parent)
    folder = tempfile.mkdtemp(prefix=prefix, dir=parent)
    if fcntl is not None:
        descriptor = os.open(os.path.join(folder, _LOCK), os.O_WRONLY | os.O_CREAT, 0o600)
        fcntl.flock(descriptor, fcntl.LOCK_EX)
        os.set_inheritable(descriptor, False)
        _held[folder] = descriptor
    return folder


def release(folder):
    """Remove ``folder`` (made by :func:`make_folder`) and give up its lock."""
    shutil.rmtree(folder, ignore_errors=True)
    descriptor = _held.pop(folder, None)
    if descriptor is not None:
        os.close(descriptor)
