"""Checks of numbers at the public boundary: one implementation, clear ``ValueError`` messages
that say what was expected and what came."""

from __future__ import annotations

import math
import numbers

import numpy as np

from mjbem.constants import NU_MAX, NU_MIN

__all__ = ["real", "finite", "positive", "nonnegative", "count", "check_material"]


def real(name: str, value, unit: str = "") -> float:
    """``value`` as a float; ValueError unless it is a real scalar (bools and arrays refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Real, np.ndarray)):
        raise ValueError(f"{name} must be a real number{_in(unit)}; got {value!r} "
                         f"({type(value).__name__})")
    if isinstance(value, np.ndarray) and (value.shape != () or not np.issubdtype(value.dtype, np.number)
                                          or np.iscomplexobj(value)):
        raise ValueError(f"{name} must be a real scalar{_in(unit)}; got an array of shape {value.shape}")
    return float(value)


def finite(name: str, value, unit: str = "") -> float:
    """A finite real number."""
    v = real(name, value, unit)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite{_in(unit)}; got {v!r}")
    return v


def positive(name: str, value, unit: str = "") -> float:
    """A finite real number > 0."""
    v = real(name, value, unit)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0{_in(unit)}; got {v!r}")
    return v


def nonnegative(name: str, value, unit: str = "") -> float:
    """A finite real number >= 0."""
    v = real(name, value, unit)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0{_in(unit)}; got {v!r}")
    return v


def count(name: str, value, minimum: int = 0) -> int:
    """An integer >= ``minimum`` (bools refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer; got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}; got {value}")
    return int(value)


def check_material(young_modulus, poisson_ratio) -> tuple[float, float]:
    """Isotropic linear-elastic constants: ``E`` finite and > 0 (Pa), ``nu`` in ``(-1, 0.5]``.

    Returns
    -------
    young_modulus, poisson_ratio : float
    """
    e = real("young_modulus", young_modulus)
    nu = real("poisson_ratio", poisson_ratio)
    if not math.isfinite(e) or e <= 0.0:
        raise ValueError(f"young_modulus must be finite and > 0 (Pa); got {e!r}")
    if not math.isfinite(nu) or not (NU_MIN < nu <= NU_MAX):
        raise ValueError(f"poisson_ratio must be in ({NU_MIN:g}, {NU_MAX:g}] (0.5 = incompressible "
                         f"is allowed); got {nu!r}")
    return e, nu


def _in(unit: str) -> str:
    return f" ({unit})" if unit else ""
