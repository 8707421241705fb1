"""Checks of numeric settings and arguments, shared by the package.

``int_field`` / ``real_field`` check the settings dataclasses' fields
(SparseConfig, SamplerConfig) and name ``owner.name``; ``int_arg`` checks a
function's count argument and names it. Each returns the value as a plain
Python number, so that a setting given as a NumPy scalar (``np.int64(80)``)
is stored, compared and hashed like the int it stands for. ``bool`` is
refused wherever a number is expected: ``True`` would pass for 1.
"""

from __future__ import annotations

import math
import numbers

__all__ = ["is_int", "int_arg", "int_field", "real_arg", "real_field"]


def is_int(v) -> bool:
    """Whether ``v`` is an integer (any ``numbers.Integral``, NumPy's included), not a bool."""
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def int_arg(name: str, v, minimum: int = 0) -> int:
    """``v`` as an int >= ``minimum``: TypeError for a non-integer (or bool),
    ValueError below ``minimum``, each naming ``name``."""
    if not is_int(v):
        raise TypeError(f"{name} must be an int, got {type(v).__name__} {v!r}")
    v = int(v)
    if v < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v}")
    return v


def int_field(owner: str, name: str, v, minimum: int = 1) -> int:
    """:func:`int_arg` for the field ``owner.name``."""
    return int_arg(f"{owner}.{name}", v, minimum)


def real_arg(name: str, v, minimum: float, *, strict: bool = False) -> float:
    """``v`` as a finite float >= ``minimum`` (> with ``strict``): TypeError for
    a non-number (or bool), ValueError out of range, each naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise TypeError(f"{name} must be a float, got {type(v).__name__} {v!r}")
    v = float(v)
    if not (math.isfinite(v) and (v > minimum if strict else v >= minimum)):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} {minimum:g}, got {v!r}")
    return v


def real_field(owner: str, name: str, v, minimum: float, *, strict: bool = False) -> float:
    """:func:`real_arg` for the field ``owner.name``."""
    return real_arg(f"{owner}.{name}", v, minimum, strict=strict)
