"""Shared array types and input validation for the pure cores.

Every core function rejects NaN/Inf inputs with :class:`NonFiniteInputError` instead of
propagating them (a NaN range is *missing*, and the range-sensor API says so explicitly; a NaN
pose is a bug upstream and must not silently become a NaN setpoint).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

# The ufunc reduction itself: np.sum's Python wrapper costs more than the sum of a small array,
# and the cores check every input (about 20 arrays per companion step).
_sum_all = np.add.reduce


class NonFiniteInputError(ValueError):
    """A core function received NaN or Inf where a finite number is required."""


def as_finite(name: str, value: Any) -> FloatArray:
    """Return ``value`` as a float64 array, raising if any element is NaN or Inf."""
    array = np.asarray(value, dtype=np.float64)
    # One pass: any NaN/Inf makes the sum non-finite; a non-finite sum of finite values
    # (overflow) is then told apart by the exact element-wise check.
    if not math.isfinite(_sum_all(array, axis=None)) and not np.isfinite(array).all():
        raise NonFiniteInputError(f"{name} contains NaN or Inf")
    return array
