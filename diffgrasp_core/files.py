"""Files the user names: what is wrong with an input path, and atomic writes that name the
user's path (never a temporary one) when they fail."""
from __future__ import annotations

import errno
import io
import os
import stat
import tempfile
from pathlib import Path

import numpy as np


def input_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be read as an input file (a phrase to follow the path), or None."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "is a loop of symbolic links"
        if e.errno == errno.ENOENT:
            return ("is a symbolic link to a file that does not exist" if p.is_symlink() else "does not exist")
        if e.errno == errno.EACCES:
            return "cannot be reached (permission denied on a folder above it)"
        return f"cannot be read ({e.strerror})"
    if stat.S_ISDIR(st.st_mode):
        return "is a folder, not a file"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file (a pipe, socket or device)"
    if not os.access(p, os.R_OK):
        return "cannot be read (permission denied)"
    return None


def output_problem(path: str | os.PathLike) -> str | None:
    """Why a file cannot be written at ``path`` (tried by creating and removing a temporary file
    next to it), or None. Folders that do not exist yet are fine where they can be made."""
    p = Path(path)
    if p.is_dir():
        return "is a folder: give a file name"
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"cannot be written: {parent} is not a folder"
    if parent != p.parent:
        return None if os.access(parent, os.W_OK | os.X_OK) else f"cannot be written: {parent} is not writable"
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{p.name}.", suffix=".probe")
    except OSError as e:
        return f"cannot be written: {parent}: {e.strerror or e}"
    os.close(fd)
    os.unlink(tmp)
    return None


def write_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in its folder renamed on success (with
    a newly created file's permissions); on failure the temporary file is removed, ``path`` is
    left as it was, and the OSError names ``path``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide it from other accounts
            os.replace(tmp, p)
        except OSError as e:
            raise OSError(e.errno, f"cannot write {p}: {e.strerror or e}", str(p)) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p


def npz_bytes(arrays: dict) -> bytes:
    """An .npz archive of ``arrays`` in memory (so a full disk fails in one place, cleanly)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _umask() -> int:
    """The process' umask without changing it (os.umask sets it, racing other threads)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022
