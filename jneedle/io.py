"""Atomic file writes: nothing a user saved is lost to a crash mid-write.

Each writer puts the data in a temporary file in the destination's folder,
flushes and ``fsync``s it, then renames it over the destination (atomic on
POSIX), and ``fsync``s the folder so that the rename itself is durable.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any

import numpy as np

__all__ = ["json_safe", "plain", "write_bytes_atomic", "write_json_atomic"]


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically (temporary file, fsync, rename).

    The file gets the usual permissions for a new file (``0o666`` less the umask).
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    descriptor, temporary = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(descriptor, 0o666 & ~umask)
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
    directory = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def plain(value: Any) -> Any:
    """A number or array as a Python float or nested list, each float32 entry as its shortest decimal.

    ``float(np.float32(0.5686103))`` is ``0.5686103105545044``: the float32
    value written out in float64 digits, noise a user never typed. The
    shortest decimal that reads back to the same float32 (``0.5686103``) is
    what is stored instead; reading it in float32 gives the identical value.
    """
    array = np.asarray(value)
    if array.dtype == np.float32:
        # str() of a NumPy float32 scalar is its shortest round-trip decimal.
        result = np.array([float(str(x)) for x in array.ravel()], dtype=float).reshape(array.shape)
    else:
        result = array.astype(float)
    return result.item() if result.ndim == 0 else result.tolist()


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (a clearance of ``inf`` without obstacles) as ``None``.

    Strict JSON has no NaN or infinity; ``null`` keeps the file readable by any parser.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {key: json_safe(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(value) for value in obj]
    return obj


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    """Writes ``obj`` as strict JSON (:func:`json_safe`) to ``path`` atomically."""
    write_bytes_atomic(path, (json.dumps(json_safe(obj), indent=indent, allow_nan=False) + "\n").encode())
