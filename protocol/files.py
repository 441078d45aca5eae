"""Durable file writes shared by everything that leaves files behind (checkpoints, the journal,
result.json, x0.npy, the iteration log, best.mcap).

A crash at any moment leaves either the old file or the new one, never a mixture: the new
bytes go to a temporary file in the same directory, which is fsynced, renamed over the target
(atomic on POSIX), and then the directory is fsynced so the rename itself survives a power
loss (without that last step a journal-less file system may bring back the old name).
"""
from __future__ import annotations

import os
from pathlib import Path


def fsync_dir(path: str | Path) -> None:
    """fsync the directory ``path`` (makes renames and deletions in it durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temp_path(path: str | Path) -> Path:
    """The temporary name beside ``path`` a writer of this process uses before replacing it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp.{os.getpid()}")


def replace_durably(tmp: str | Path, path: str | Path) -> None:
    """Move the finished file ``tmp`` over ``path``: fsync it, rename, fsync the directory."""
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old or the new file."""
    tmp = temp_path(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)
