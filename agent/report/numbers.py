"""How the report writes a number: to what it means, the same in the terminal, the page and the
plots. metrics.json keeps full precision; everything people read goes through here."""

from __future__ import annotations

import math
from typing import Any

NONE = "—"


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def seconds(v: Any) -> str:
    """[s] to 0.01 s: a frame at 100 Hz."""
    return f"{v:.2f} s" if _finite(v) else NONE


def ms(v: Any) -> str:
    """[ms] to 0.1 ms."""
    return f"{v:.1f} ms" if _finite(v) else NONE


def metres(v: Any) -> str:
    """[m] to the millimetre."""
    return f"{v:.3f} m" if _finite(v) else NONE


def percent(fraction: Any) -> str:
    """A share of what was expected, to 0.1 %, rounded down: a stream that holds 99.86 % fails
    the 99.9 % threshold, and "99.9 %" beside a failed check would be a second story; 99.97 %
    is not "100.0 %" either. The 1e-9 keeps 0.999 (99.899999… in floating point) at 99.9."""
    if not _finite(fraction):
        return NONE
    return f"{math.floor(fraction * 1000.0 + 1e-9) / 10.0:.1f} %"


def count(v: Any) -> str:
    """An integer with thin-space thousands (23 825), as the README writes them."""
    return f"{int(v):,}".replace(",", "\u2009") if _finite(v) else NONE


def plain(v: Any) -> str:
    """Anything else: a float to 4 significant digits, the rest as text."""
    if v is None:
        return NONE
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def utc(stamp: Any) -> str:
    """An ISO 8601 time stamp to the millisecond (the log keeps microseconds)."""
    if not isinstance(stamp, str):
        return plain(stamp)
    head, dot, tail = stamp.partition(".")
    if not dot:
        return stamp
    digits = "".join(c for c in tail if c.isdigit())
    zone = tail[len(digits):]
    return f"{head}.{digits[:3]}{zone}"
