"""The engine's triangular solves (the weighted change of variables) against SciPy's LAPACK."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from taskprio.hierarchy.engine.triangular import rows_times_inverse_transpose, solve_transpose


@pytest.mark.parametrize("n, m", [(1, 1), (2, 5), (9, 18), (38, 60)])
@pytest.mark.parametrize("condition", [1.0, 1e4, 1e10])
def test_triangular_solves_equal_lapack(n: int, m: int, condition: float) -> None:
    """J L^-T and L^-T z equal scipy.linalg.solve_triangular to the round-off that the
    condition number of L allows, for SPD weights of condition 1 to 1e10."""
    rng = np.random.default_rng(n * 1000 + m)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    W = (q * np.geomspace(1.0, 1.0 / condition, n)) @ q.T
    L = np.linalg.cholesky(0.5 * (W + W.T))
    J = rng.normal(size=(m, n))
    z = rng.normal(size=n)
    out = np.empty((m, n))
    rows_times_inverse_transpose(J, L, out)
    x = np.empty(n)
    solve_transpose(L, z, x)
    ref_A = sla.solve_triangular(L, J.T, lower=True).T
    ref_x = sla.solve_triangular(L, z, lower=True, trans="T")
    tol = 1e-13 * np.sqrt(condition) * n
    assert np.max(np.abs(out - ref_A)) <= tol * max(1.0, float(np.max(np.abs(ref_A))))
    assert np.max(np.abs(x - ref_x)) <= tol * max(1.0, float(np.max(np.abs(ref_x))))
