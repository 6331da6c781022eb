"""Writing results atomically: the one way russ_sim puts a file on disk, so a crash or a
kill never leaves a half-written file where a reader expects a whole one."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def atomic_path(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside `path` to write to; on success it replaces `path`
    (readable by all, 0644), on any failure it is removed and `path` is left as it was.
    `suffix` lets writers that infer the format from the name see the right one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def usable_dir(path: Path) -> Path:
    """`path` as a folder results can be written to, checked before any work: created if
    missing, a probe file written and removed in it. OSError naming the folder otherwise."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"output folder {path} is an existing file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OSError(f"output folder {path} cannot be created or written: {exc.strerror or exc}") from None
    return path


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def plain(v):
    """NumPy arrays and scalars as Python values (non-finite floats as None); others unchanged."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, float)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def jsonable(v):
    """json `default=`: NumPy values as Python ones; anything else is an error."""
    if isinstance(v, (np.ndarray, np.generic)):
        return plain(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def _strict(o):
    """Containers walked, NumPy values and non-finite floats made plain (json would write NaN)."""
    if isinstance(o, dict):
        return {k: _strict(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_strict(v) for v in o]
    if isinstance(o, np.ndarray):
        return _strict(o.tolist())
    return plain(o)


def dumps(obj, indent: int | None = None) -> str:
    """Strict JSON text (NaN/inf as null, NumPy values as Python ones); others must be JSON types."""
    return json.dumps(_strict(obj), indent=indent, default=jsonable, allow_nan=False)


def write_json(path: Path, obj) -> None:
    write_text(path, dumps(obj, indent=2) + "\n")
