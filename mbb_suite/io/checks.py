"""Up-front argument checks: a bad argument is refused before any work, naming it
(``--lam must be in [0, 1], got 1.5``); ``mbb-suite`` prints a :class:`UserError` as one line and exits 2."""

from __future__ import annotations

import math
import numbers


class UserError(ValueError):
    """A bad argument, input file or artifact (not a bug): ``mbb-suite`` prints ``error: <message>``
    and exits 2. A ``ValueError``, so callers that catch those keep working."""


def _number(v) -> str:
    return str(v) if isinstance(v, numbers.Integral) else f"{v:g}"


def _interval(low, high, low_open: bool, high_open: bool) -> str:
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{_number(low)}, {_number(high)}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {_number(low)}"
    return f"{'<' if high_open else '<='} {_number(high)}"


def check_int(name: str, value, low: int | None = None, high: int | None = None, *, optional: bool = False):
    """``value`` as an int in ``[low, high]`` (either bound may be None); ``None`` passes if ``optional``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise UserError(f"{name} must be an integer, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise UserError(f"{name} must be {_interval(low, high, False, False)}, got {value}")
    return int(value)


def check_number(name: str, value, low: float | None = None, high: float | None = None, *,
                 low_open: bool = False, high_open: bool = False, optional: bool = False):
    """``value`` as a finite float in the interval (``low_open``/``high_open``: bound excluded)."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise UserError(f"{name} must be a finite number, got {value!r}")
    bad_low = low is not None and (value <= low if low_open else value < low)
    bad_high = high is not None and (value >= high if high_open else value > high)
    if bad_low or bad_high:
        raise UserError(f"{name} must be {_interval(low, high, low_open, high_open)}, got {value:g}")
    return float(value)


def check_choice(name: str, value, choices) -> str:
    if value not in tuple(choices):
        raise UserError(f"{name} must be one of {', '.join(map(str, choices))}, got {value!r}")
    return value
