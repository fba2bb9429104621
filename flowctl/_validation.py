"""Shared argument checks: every public function raises a clear error naming its argument."""

from __future__ import annotations

from typing import Any

import numpy as np


def as_finite_array(value: Any, name: str, *, ndim: int | tuple[int, ...] | None = None,
                    dtype: Any = float) -> np.ndarray:
    """Return ``value`` as an ndarray, raising if it holds NaN/inf or has the wrong ndim.

    Parameters
    ----------
    value : array_like
        The data to check.
    name : str
        Argument name used in the error message.
    ndim : int or tuple of int, optional
        Allowed numbers of dimensions.
    dtype : dtype, optional
        Target dtype (default float64).
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numeric array, got {type(value).__name__}") from exc
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise ValueError(f"{name} must have ndim in {allowed}, got shape {arr.shape}")
    # One reduction instead of an n-sized boolean temporary: a sum of finite values is
    # finite unless it overflows, and any NaN/inf makes it non-finite, so the exact
    # element-wise check runs only when the sum is not finite.
    with np.errstate(over="ignore", invalid="ignore"):
        total = arr.sum()
    if not np.isfinite(total) and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")
    return arr


def positive(value: Any, name: str, *, strict: bool = True) -> float:
    """Return ``value`` as float, raising unless it is finite and > 0 (>= 0 if not strict)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}") from exc
    if not np.isfinite(v) or (v <= 0 if strict else v < 0):
        rel = "> 0" if strict else ">= 0"
        raise ValueError(f"{name} must be finite and {rel}, got {value!r}")
    return v


def nonneg_int(value: Any, name: str, *, minimum: int = 0) -> int:
    """Return ``value`` as int, raising unless it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


class SimulationDiverged(RuntimeError):
    """Raised when a simulation produces non-finite or exploding values.

    Attributes
    ----------
    time : float
        Simulation time at which divergence was detected.
    where : str
        Human-readable location (grid index, state index, ...).
    """

    def __init__(self, message: str, *, time: float | None = None, where: str = "") -> None:
        super().__init__(message)
        self.time = time
        self.where = where
