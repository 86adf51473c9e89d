"""Field checks shared by the wire messages' constructors and the decoder, and the error type.

Every failure raises :class:`WireError`, whose ``reason`` (one of :data:`WIRE_REASONS`) is meant
as a drop-counter key. Here: integer and float fields, float and id arrays (shape, finiteness,
uniqueness), the information matrix (symmetric positive definite, from its upper triangle), and
the STATUS JSON body (finite float64 numbers only). Pure numpy and json.
"""

from __future__ import annotations

import json
import math
from typing import Any, Final, Literal, get_args

import numpy as np
import numpy.typing as npt

from estimator.core.types import FloatArray, IntArray
from estimator.wire_layout import MAX_STATUS_BYTES, PD_RELATIVE_TOLERANCE

#: Relative asymmetry tolerated in a constructed Ω̃ (the wire carries the upper triangle only).
SYMMETRY_RELATIVE_TOLERANCE: Final = 1e-9
STATE_SIZES: Final = (4, 6)
I64_MIN: Final = -(2**63)
I64_MAX: Final = 2**63 - 1
U16_MAX: Final = 2**16 - 1
U32_MAX: Final = 2**32 - 1

WireReason = Literal[
    "magic",
    "version",
    "type",
    "fleet",
    "sender",
    "length",
    "shape",
    "value",
    "nonfinite",
    "not_symmetric",
    "not_pd",
    "duplicate",
    "json",
    "window",
]
WIRE_REASONS: Final[tuple[WireReason, ...]] = get_args(WireReason)  # in the order above


class WireError(ValueError):
    """A payload or a message field is invalid; ``reason`` is a short counter key."""

    def __init__(self, reason: WireReason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason: WireReason = reason
        self.detail = detail


def int_field(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise WireError("value", f"{name} must be an integer")
    result = int(value)
    if not lo <= result <= hi:
        raise WireError("value", f"{name}={result} outside [{lo}, {hi}]")
    return result


def float_field(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise WireError("value", f"{name} must be a real number")
    result = float(value)
    if not math.isfinite(result):
        raise WireError("nonfinite", f"{name} is NaN or Inf")
    return result


def frozen(array: npt.NDArray[Any]) -> npt.NDArray[Any]:
    array.setflags(write=False)
    return array


def frozen_index(array: npt.NDArray[Any]) -> IntArray:
    return frozen(np.asarray(array, dtype=np.intp))


TRIU: Final[dict[int, tuple[IntArray, IntArray]]] = {
    n: (frozen_index(rows), frozen_index(cols))
    for n, (rows, cols) in ((n, np.triu_indices(n)) for n in STATE_SIZES)
}


def float_array(name: str, value: object, shape: tuple[int | None, ...]) -> FloatArray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError("value", f"{name} is not a float array") from exc
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        raise WireError("shape", f"{name} has shape {array.shape}, expected {shape}")
    if not np.all(np.isfinite(array)):
        raise WireError("nonfinite", f"{name} contains NaN or Inf")
    return frozen(array)


def id_array(name: str, value: object, hi: int, *, max_count: int) -> IntArray:
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise WireError("shape", f"{name} must be a 1-D integer array") from exc
    if array.size == 0:
        array = array.astype(np.int64).reshape(array.shape)
    if array.dtype.kind not in "iu" or array.ndim != 1:
        raise WireError("shape", f"{name} must be a 1-D integer array")
    if array.shape[0] > max_count:
        raise WireError("shape", f"{name} has {array.shape[0]} entries, at most {max_count}")
    if array.size and (int(array.min()) < 0 or int(array.max()) > hi):
        raise WireError("value", f"{name} outside [0, {hi}]")
    return frozen(unique_ids(name, array.astype(np.int64)))  # a copy


def triu(n: int) -> tuple[IntArray, IntArray]:
    """Row and column indices of the upper triangle (``np.triu_indices(n)`` order)."""
    return TRIU[n]


def check_information_matrix(
    information_matrix: FloatArray, *, symmetric: bool = False
) -> FloatArray:
    """Return Ω̃ made exactly symmetric from its upper triangle; raise unless PD.

    ``symmetric=True`` (the decoder, which built Ω̃ from the upper triangle) skips the symmetry
    check and the copy. The entries must already be finite and n in :data:`STATE_SIZES`.
    """
    if information_matrix.shape[0] == 0:
        return information_matrix
    rows, cols = triu(information_matrix.shape[-1])
    upper = information_matrix[:, rows, cols]
    # Scale each target's Ω̃ into [-1, 1]: no overflow, eigenvalue ratios unchanged.
    scale = np.abs(upper).max(axis=1)
    if not scale.all():
        raise WireError("not_pd", "information_matrix is zero for a target")
    if symmetric:
        matrix = information_matrix
    else:
        lower = information_matrix[:, cols, rows]
        if (np.abs(upper - lower) > SYMMETRY_RELATIVE_TOLERANCE * scale[:, None]).any():
            raise WireError("not_symmetric", "information_matrix is not symmetric")
        matrix = np.empty_like(information_matrix)
        matrix[:, rows, cols] = upper
        matrix[:, cols, rows] = upper
    scaled = matrix / scale[:, None, None]
    # Fast sufficient test: entries in [-1, 1] give λ_max ≤ n, so a Cholesky factor of
    # scaled − n·tol·I proves λ_min > tol·λ_max. Only if it fails are the eigenvalues needed.
    n = matrix.shape[-1]
    try:
        np.linalg.cholesky(scaled - (n * PD_RELATIVE_TOLERANCE) * np.eye(n))
    except np.linalg.LinAlgError:
        pass
    else:
        return frozen(matrix)
    try:
        eigenvalues = np.linalg.eigvalsh(scaled)
    except np.linalg.LinAlgError as exc:
        raise WireError("not_pd", "information_matrix eigen decomposition failed") from exc
    if (
        not np.isfinite(eigenvalues).all()
        or (eigenvalues[:, 0] <= PD_RELATIVE_TOLERANCE * np.abs(eigenvalues[:, -1])).any()
    ):
        raise WireError("not_pd", "information_matrix is not positive definite")
    return frozen(matrix)


def unique_ids(name: str, ids: IntArray) -> IntArray:
    if len(set(ids.tolist())) != ids.shape[0]:
        raise WireError("duplicate", f"{name} has duplicate entries")
    return ids


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not allowed")


class _NonFiniteNumberError(ValueError):
    """A JSON number that is no finite float64 (``1e999``, a 400-digit integer)."""


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _NonFiniteNumberError(text[:40])
    return value


def _finite_int(text: str) -> int:
    value = int(text)
    try:
        float(value)  # a reader's float() of it must not overflow
    except OverflowError as exc:
        raise _NonFiniteNumberError(text[:40]) from exc
    return value


def parse_json_object(text: bytes) -> dict[str, Any]:
    try:
        body = json.loads(
            text.decode("utf-8"),
            parse_constant=_reject_constant,
            parse_float=_finite_float,
            parse_int=_finite_int,
        )
    except _NonFiniteNumberError as exc:
        raise WireError("nonfinite", f"status body has a number beyond float64: {exc}") from exc
    except (ValueError, RecursionError) as exc:
        raise WireError("json", "status body is not valid JSON") from exc
    if not isinstance(body, dict):
        raise WireError("json", "status body is not a JSON object")
    return body


def _json_default(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dump_json_object(body: Any) -> bytes:
    """A STATUS body as compact UTF-8 JSON; raise :class:`WireError` ("json", "length")."""
    try:
        text = json.dumps(
            dict(body),
            allow_nan=False,
            ensure_ascii=False,
            separators=(",", ":"),
            default=_json_default,
        ).encode("utf-8")
    except (TypeError, ValueError, RecursionError) as exc:
        raise WireError("json", f"status body is not JSON-serialisable: {exc}") from exc
    if len(text) > MAX_STATUS_BYTES:
        raise WireError("length", f"status body {len(text)} bytes > {MAX_STATUS_BYTES}")
    return text
