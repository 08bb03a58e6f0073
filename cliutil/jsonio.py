"""Strict, atomic JSON files (``report.json``): shared by the `companion` and `sim-bridge` programs.

:func:`write_json_atomic` writes strict JSON (RFC 8259: no ``NaN``/``Infinity``; a non-finite
float becomes ``null``, numpy scalars and arrays become numbers and lists) to a temporary file in
the target's directory, fsyncs it, renames it over the target (:func:`os.replace`, atomic on
POSIX) and fsyncs the directory: a reader sees the old file or the new one, never a torn one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float as None, numpy scalars/arrays as Python values,
    tuples as lists and dict keys as strings (what :func:`json.dumps` with
    ``allow_nan=False`` accepts)."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    tolist = getattr(obj, "tolist", None)  # numpy scalar or array
    if callable(tolist):
        return json_safe(tolist())
    return obj


def write_json_atomic(path: str | Path, obj: Any, indent: int | None = 2) -> Path:
    """Write ``obj`` as strict JSON (non-finite floats as null) to ``path`` atomically (temp
    file + fsync + os.replace + directory fsync); returns the path."""
    path = Path(path)
    text = json.dumps(json_safe(obj), indent=indent, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
    return path
