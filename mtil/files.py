"""Atomic file writes: a reader (or a crash, a full or read-only disk) never sees half a file."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """``data`` at ``path``: a temporary file beside it (same filesystem, whatever ``TMPDIR`` is), fsynced,
    renamed over it, the directory fsynced. On any error the temporary file is removed and the old ``path`` is
    untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # not possible on some platforms; the rename itself is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json(path: str | Path, data: Any) -> Path:
    """``data`` as indented JSON at ``path``, atomically."""
    return atomic_write_bytes(path, json.dumps(data, indent=1).encode())


def append_line(path: str | Path, line: str) -> Path:
    """``line`` added at the end of the text file ``path`` (created if missing), atomically: the whole file is
    written again beside it and renamed over it, so a crash leaves either the old lines or all of them, never
    half a line (an append with ``open("a")`` can, and on some filesystems is not atomic at all). For the small
    logs of a benchmark (a line per run), not for large files."""
    path = Path(path)
    old = path.read_bytes() if path.exists() else b""
    if old and not old.endswith(b"\n"):
        old += b"\n"
    return atomic_write_bytes(path, old + line.rstrip("\n").encode() + b"\n")


def write_torch(path: str | Path, obj: Any) -> Path:
    """``torch.save(obj)`` at ``path``, atomically."""
    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return atomic_write_bytes(path, buffer.getbuffer())
