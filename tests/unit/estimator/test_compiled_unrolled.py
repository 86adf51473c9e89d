"""The generated written-out inverses: up to date with their generator, and equal to LAPACK's.

The generator is plain Python; the equality runs the generated source without numba (its
functions are ordinary Python over numpy scalars once the decorator is replaced), so it checks
the algebra where numba is absent too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.core import compiled_unrolled_source

GENERATED = Path(compiled_unrolled_source.__file__).with_name("compiled_unrolled.py")


def test_the_generated_module_is_what_the_generator_writes() -> None:
    assert GENERATED.read_text() == compiled_unrolled_source.module_source()


def _plain_functions() -> dict[str, Any]:
    """The generated functions as plain Python (no numba): the module's source after its
    header, with ``jit`` the identity."""
    source = compiled_unrolled_source.module_source()
    body = source[source.index("\n\n@jit") :]
    namespace: dict[str, Any] = {"np": np, "Any": Any, "jit": lambda f: f}
    exec(compile(body, str(GENERATED), "exec"), namespace)  # our own generated code
    return namespace


@pytest.mark.parametrize("n", compiled_unrolled_source.SIZES)
def test_written_out_inverse_equals_lapack_and_rejects_a_non_pd_matrix(n: int) -> None:
    inverse = _plain_functions()[f"inverse_{n}"]
    rng = np.random.default_rng(n)
    x = rng.standard_normal((3, n, n))
    mats = x @ np.swapaxes(x, -1, -2) + 0.5 * np.eye(n)
    mats[2] = -np.eye(n)
    out = np.full((n, n, 3), -7.0)
    assert inverse(mats, 0, out, 0) and inverse(mats, 1, out, 1)
    assert not inverse(mats, 2, out, 2)
    np.testing.assert_allclose(
        out[:, :, :2].transpose(2, 0, 1), np.linalg.inv(mats[:2]), atol=1e-10
    )
    assert (out[:, :, 2] == -7.0).all()  # nothing written for the rejected matrix
