"""The one formatter of an estimate with its interval: ``"mean [low, high]"`` or ``"mean ± h"``."""

from __future__ import annotations

import math

#: What a missing estimate prints as.
MISSING = "–"


def format_interval(
    mean: float, low: float, high: float, digits: int = 2, *, style: str = "brackets"
) -> str:
    """``"1.00 [0.50, 1.50]"`` (``style="brackets"``) or ``"1.00 ± 0.50"`` (``"pm"``, the
    half-width of a symmetric interval). A missing mean prints :data:`MISSING`; a missing
    bound prints the mean alone."""
    if style not in ("brackets", "pm"):
        raise ValueError(f"style must be 'brackets' or 'pm', got {style!r}")
    if not math.isfinite(mean):
        return MISSING
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{mean:.{digits}f}"
    if style == "pm":
        return f"{mean:.{digits}f} ± {(high - low) / 2:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def format_number(value: float, digits: int = 2, missing: str = "n/a") -> str:
    """``value`` with ``digits`` decimals, ``missing`` when it is not finite."""
    return missing if not math.isfinite(value) else f"{value:.{digits}f}"


def format_duration(seconds: float) -> str:
    """``3723.4`` -> ``"1 h 02 min 03 s"``."""
    if not math.isfinite(seconds) or seconds < 0:
        return "n/a"
    total = int(round(seconds))
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours} h {minutes:02d} min {secs:02d} s"
    if minutes:
        return f"{minutes} min {secs:02d} s"
    return f"{seconds:.1f} s"
