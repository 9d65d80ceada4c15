"""How numbers, durations and timestamps read in a report (tables, metrics, provenance)."""

from __future__ import annotations

import datetime as _dt
import math

MISSING = "\u2014"  # em dash: a value that is missing or was not finite
_GROUP = "\u202f"  # narrow no-break space, the SI thousands separator
SIGNIFICANT = 4


def format_number(v, significant: int = SIGNIFICANT) -> str:
    """A number as a reviewer reads it: ``significant`` digits, no float noise.

    Integers print in full (grouped by thousands from 10 000 on); floats with ``significant``
    significant digits and no trailing zeros; magnitudes below 1e-3 or from 1e5 on in
    scientific notation (``1.235e5``). ``None`` and non-finite values print as an em dash,
    booleans as yes / no.

    Examples
    --------
    >>> format_number(0.123456), format_number(123456.7), format_number(3.0), format_number(12345)
    ('0.1235', '1.235e5', '3', '12\u202f345')
    """
    if v is None:
        return MISSING
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}".replace(",", _GROUP) if abs(v) >= 10_000 else str(v)
    v = float(v)
    if not math.isfinite(v):
        return MISSING
    if v == 0:
        return "0"
    if 1e-3 <= abs(v) < 1e5:
        decimals = max(0, significant - 1 - math.floor(math.log10(abs(v))))
        text = f"{v:.{decimals}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
        return text
    mantissa, exponent = f"{v:.{significant - 1}e}".split("e")
    if "." in mantissa:
        mantissa = mantissa.rstrip("0").rstrip(".")
    return f"{mantissa}e{int(exponent)}"


def format_value(v) -> str:
    """:func:`format_number` for numbers; strings as they are; lists as ``[a, b, …]``."""
    if v is None or isinstance(v, (bool, int, float)):
        return format_number(v)
    if isinstance(v, (list, tuple)):
        shown = ", ".join(format_value(x) for x in v[:8])
        return f"[{shown}, \u2026 {len(v)} values]" if len(v) > 8 else f"[{shown}]"
    if isinstance(v, dict) and not v:
        return MISSING
    return str(v)


def format_duration(seconds) -> str:
    """``12.3 s``, ``4 min 05 s`` or ``2 h 03 min``; an em dash when unknown."""
    if seconds is None or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        return MISSING
    if seconds < 60:
        return f"{format_number(float(seconds), 3)} s"
    whole = int(round(seconds))
    if whole < 3600:
        return f"{whole // 60} min {whole % 60:02d} s"
    return f"{whole // 3600} h {whole % 3600 // 60:02d} min"


def format_timestamp(stamp) -> str:
    """A run's ``started`` stamp (``20250102T030405Z``) as ``2025-01-02 03:04:05 UTC``."""
    if not stamp:
        return MISSING
    try:
        when = _dt.datetime.strptime(str(stamp), "%Y%m%dT%H%M%SZ")
    except ValueError:
        return str(stamp)
    return when.strftime("%Y-%m-%d %H:%M:%S UTC")


def flatten(metrics: dict, prefix: str = "") -> list[tuple[str, object]]:
    """Nested metrics as ``(dotted.key, value)`` pairs in their order; lists stay values.

    Examples
    --------
    >>> flatten({"states": {"T_1": {"rmse": 0.5}}, "n": 3})
    [('states.T_1.rmse', 0.5), ('n', 3)]
    """
    out: list[tuple[str, object]] = []
    for key, value in metrics.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict) and value:
            out.extend(flatten(value, dotted))
        else:
            out.append((dotted, value))
    return out
