"""Atomic file writes: the one way cmfit writes an output file.

A file is written under a hidden temporary name in its own folder, flushed to disk and renamed over the target.
``os.replace`` within one folder is atomic, so a reader (or a resume after a kill at any moment) sees the old
file or the whole new one, never a torn one. A killed writer leaves at most a hidden ``.NAME.*.tmp`` beside it.
"""
from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Any, Callable, IO

__all__ = ["atomic_write", "write_bytes", "write_text", "write_json"]


def atomic_write(path: str | os.PathLike, write: Callable[[IO], Any], text: bool = False) -> Path:
    """Write ``path`` by calling ``write(f)`` on an open temporary file, then renaming it into place.

    Args:
        path: the target; its folder is created.
        write: fills the file object it is given (binary, or text when ``text``). It gets a file object, not a
            name, so writers that add suffixes to names (``np.savez``) or guess formats from them (PIL) cannot
            write elsewhere.
    Returns:
        The target path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    # os.open with 0o666 lets the umask decide the permissions, as a plain open() of the target would
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w" if text else "wb", **({"encoding": "utf-8"} if text else {})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda f: f.write(text), text=True)


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = None) -> Path:
    """JSON without NaN or infinity (``allow_nan=False``): a non-finite number in an output is a bug to report,
    not a literal that strict JSON readers reject later."""
    return write_text(path, json.dumps(obj, indent=indent, allow_nan=False))
