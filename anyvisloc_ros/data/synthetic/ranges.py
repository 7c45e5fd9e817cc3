"""The (min, max) fields of the synthetic specs (FlightSpec, ViewSamplingConfig), checked one way."""
from __future__ import annotations


def min_max(field: str, v, lo: float, hi: float) -> tuple[float, float]:
    """``v`` as a float pair with ``lo <= min <= max <= hi``; a ValueError naming ``field`` otherwise."""
    try:
        a, b = (float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be (min, max), got {v!r}") from None
    if not (lo <= a <= b <= hi):
        raise ValueError(f"{field} must satisfy {lo} <= min <= max <= {hi}, got {v!r}")
    return a, b
