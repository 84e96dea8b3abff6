"""The record line's encoders: numpy values to JSON, one compact line a tick (a leaf).

The daemon's telemetry and record line, the status and the live view's messages are all
encoded here, so that the records (:mod:`fleetd.runtime.record`) and the view
(:mod:`fleetd.view.foxglove`) share one encoder without importing each other.
"""

from __future__ import annotations

import json
import math
from importlib import metadata
from typing import Any

import numpy as np

try:
    import orjson as _orjson
except ImportError:  # pragma: no cover - orjson is a dependency; the stdlib path still works
    _orjson = None  # type: ignore[assignment]
_NUMPY = 0 if _orjson is None else _orjson.OPT_SERIALIZE_NUMPY
"""orjson writes numpy arrays and scalars itself (see :func:`encode_line`)."""


def fleetd_version() -> str:
    """Return the installed fleetd version (``"unknown"`` when not installed)."""
    try:
        return metadata.version("fleetd")
    except metadata.PackageNotFoundError:
        return "unknown"


def jsonable(value: Any) -> Any:
    """Return ``value`` with numpy arrays and scalars as lists and floats, NaN/inf as None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return jsonable(value.tolist())
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def _orjson_default(value: Any) -> Any:
    """The hook of orjson for what it does not encode itself (numpy it does not know)."""
    if isinstance(value, np.ndarray | np.generic):
        return jsonable(value)
    raise TypeError(type(value).__name__)


def encode_line(obj: dict[str, Any]) -> str:
    """Encode one record line as compact JSON (no newline), as :func:`jsonable` makes it.

    orjson writes the same values (NaN and infinity as null, numpy arrays and scalars as lists
    and numbers; a float may be spelled otherwise: ``0.00001`` for ``1e-05``) in a fraction of
    the time, and the daemon writes this line
    every tick; what it refuses (a non-string key, an integer over 64 bits, an unknown type, a
    non-contiguous array) goes the standard library's way, as before. (One difference: a
    float32 array's numbers get float32's shortest digits; fleetd's arrays are float64.)
    """
    if _orjson is not None:
        try:
            return str(_orjson.dumps(obj, default=_orjson_default, option=_NUMPY).decode())
        except (TypeError, _orjson.JSONEncodeError):
            pass
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False)


def encode_json(obj: dict[str, Any]) -> bytes:
    """:func:`encode_line` as UTF-8 bytes (a payload): the same JSON values, encoded once."""
    if _orjson is not None:
        try:
            return bytes(_orjson.dumps(obj, default=_orjson_default, option=_NUMPY))
        except (TypeError, _orjson.JSONEncodeError):
            pass
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False).encode()


def read_json(payload: bytes) -> Any:
    """Decode what :func:`encode_json` wrote (plain dicts, lists, numbers, strings, None)."""
    if _orjson is not None:
        return _orjson.loads(payload)
    return json.loads(payload)


__all__ = ["encode_json", "encode_line", "fleetd_version", "jsonable", "read_json"]
