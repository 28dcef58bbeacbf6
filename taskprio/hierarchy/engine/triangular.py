r"""Triangular solves of a weighted problem, compiled: the change of variables :math:`z = L^T x`.

With an SPD weight :math:`W = L L^T` (L lower triangular, e.g. the Cholesky factor of the mass
matrix) the levels are solved on :math:`A = J L^{-T}` and mapped back with
:math:`x = L^{-T} z` (:mod:`taskprio.hierarchy.solve`). At control sizes (n up to a few dozen)
these loops cost microseconds, where a threaded BLAS call pays thread wake-ups of far more on
a busy machine.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from taskprio.jit import njit

Array = NDArray[np.float64]


def rows_times_inverse_transpose(J: Array, L: Array, out: Array) -> None:
    r"""Write out = J L^{-T}: row a of out solves :math:`L a^T = j^T` (forward substitution)."""
    m, n = J.shape
    for i in range(m):
        for c in range(n):
            acc = J[i, c]
            for k in range(c):
                acc -= L[c, k] * out[i, k]
            out[i, c] = acc / L[c, c]


def solve_transpose(L: Array, z: Array, x: Array) -> None:
    r"""Write x with :math:`L^T x = z` (back substitution)."""
    n = z.shape[0]
    for c in range(n - 1, -1, -1):
        acc = z[c]
        for k in range(c + 1, n):
            acc -= L[k, c] * x[k]
        x[c] = acc / L[c, c]


rows_times_inverse_transpose = njit(rows_times_inverse_transpose, fastmath=True)
solve_transpose = njit(solve_transpose, fastmath=True)
