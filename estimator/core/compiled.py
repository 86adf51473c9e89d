"""Optional compiled kernels (numba, ``pip install 'hullwatch[fast]'``) for the DEKF's hot loops.

Each kernel computes what the numpy reference it replaces computes (no fast-math): most in
the same IEEE operations and order, the fused correction (its information form and lines 9–10)
one matrix at a time in another order, so they agree to rounding, not always bit for bit; the
tests hold them equal to 1e-12 and skip this side when numba is not importable. The numpy
functions of :mod:`estimator.core.dekf` stay the reference: they call :func:`kernels` and fall
back to numpy when it returns None.

``HULLWATCH_COMPILED=0`` in the environment turns the kernels off (the numpy path everywhere).
numba is imported, and the kernels compiled (cached on disk), on the first call that wants them:
``dekf`` asks only for batches of 512 matrices or more.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

#: Set by :func:`kernels` after its first call: the kernels, or False when unavailable.
_LOADED: Kernels | bool | None = None


@dataclass(frozen=True, slots=True)
class Kernels:
    """The compiled functions (numba dispatchers; their contracts are in compiled_kernels.py)."""

    inverse_spd: Any
    information_form: Any
    state_form: Any
    predict_constant_velocity: Any
    information_correction: Any


def enabled_by_environment() -> bool:
    """False when ``HULLWATCH_COMPILED`` is ``0``, ``false``, ``no`` or ``off``."""
    return os.environ.get("HULLWATCH_COMPILED", "1").strip().lower() not in {
        "0",
        "false",
        "no",
        "off",
    }


def kernels() -> Kernels | None:
    """The compiled kernels, or None when numba is missing or they are turned off."""
    global _LOADED
    if not enabled_by_environment():
        return None
    if _LOADED is None:
        try:
            _LOADED = _compile()
        except (ImportError, OSError):  # no numba, or one whose llvmlite cannot load
            _LOADED = False
    return _LOADED if isinstance(_LOADED, Kernels) else None


def _compile() -> Kernels:  # pragma: no cover - exercised only where numba is installed
    from estimator.core import compiled_kernels as k

    return Kernels(
        inverse_spd=k.inverse_spd,
        information_form=k.inverse_matvec,
        state_form=k.inverse_matvec,
        predict_constant_velocity=k.predict_constant_velocity,
        information_correction=k.information_correction,
    )
