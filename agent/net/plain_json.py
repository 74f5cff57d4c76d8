"""Plain JSON values from whatever a status, a diagnostic or a summary holds.

One conversion for the wire's JSON bodies (Status, Diag), the MCAP log, the report's metrics
and `run.json`, so that a value is written the same way everywhere.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson


def json_clean(value: Any) -> Any:
    """Plain JSON types only; non-finite floats (NaN, ±inf) become None (null).

    Mappings become dicts with string keys; lists, tuples and numpy arrays become lists; numpy
    scalars become bool, int or float; enums their value; dataclass instances a dict of their
    fields. Anything else becomes a float if it has one (Decimal, Fraction), else its `str()`,
    so that one odd field cannot stop a status or a recording.
    """
    kind = type(value)  # exact types first: these bodies are mostly floats, dicts, tuples
    if kind is float:
        return value if math.isfinite(value) else None
    if kind is bool or kind is str or kind is int or value is None:
        return value
    if kind is dict:
        return {k if type(k) is str else str(k): json_clean(v) for k, v in value.items()}
    if kind is tuple or kind is list:
        return [json_clean(v) for v in value]
    names = _FIELD_NAMES.get(kind)
    if names is not None:
        return {name: json_clean(getattr(value, name)) for name in names}
    return _json_clean_other(value)


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}
"""Field names of the dataclasses met so far (dataclasses.fields builds its tuple per call)."""


def _json_clean_other(value: Any) -> Any:
    if isinstance(value, bool | str):  # subclasses of the exact types above
        return value
    if isinstance(value, float | np.floating):  # before int: the common case in these bodies
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, enum.Enum):
        return json_clean(value.value)
    if isinstance(value, Mapping):
        return {str(k): json_clean(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        names = _FIELD_NAMES[type(value)] = tuple(f.name for f in dataclasses.fields(value))
        return {name: json_clean(getattr(value, name)) for name in names}
    if isinstance(value, np.ndarray):
        return json_clean(value.tolist())
    if isinstance(value, list | tuple):
        return [json_clean(v) for v in value]
    try:
        f = float(value)
    except (TypeError, ValueError):
        return str(value)
    return f if math.isfinite(f) else None


def json_bytes(value: Any, *, cleaned: bool = False) -> bytes:
    """Compact JSON of `json_clean(value)`, as the wire's JSON bodies and the log write it
    (cleaned: `value` is json_clean's output already, and is not cleaned again).

    orjson (a 20-counter status 47 → 13 µs against the json module; the shortest text that
    reads back as the same double); the json module only for an integer beyond 64 bits, which
    orjson refuses.
    """
    clean = value if cleaned else json_clean(value)
    try:
        return orjson.dumps(clean)
    except TypeError:
        # allow_nan=False: after json_clean nothing non-finite is left; fail loudly otherwise.
        return json.dumps(clean, allow_nan=False, separators=(",", ":")).encode("utf-8")
