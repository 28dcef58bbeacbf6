"""The JAX backend of the batch resolvers against the reference recursion, one by one.

``backend="jax"`` runs :mod:`taskprio.hierarchy.batch_jax` (the reference's rules in JAX,
vmapped over the batch, float64) on whatever device JAX has (the CPU here; a GPU where
``jax[cuda]`` is installed). Every problem is compared with ``resolve_velocity(...,
backend="reference")`` (NumPy's LAPACK SVD, a different code path) to 1e-9 on random,
rank-deficient, conflicting and ill-conditioned batches, every method, projector and
built-in policy, the backends asserted on both sides.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from test_batch import levels, mixed_batch

from taskprio.errors import TaskprioError
from taskprio.hierarchy import resolve_velocity
from taskprio.hierarchy.batch import (
    JAX_MODES,
    BatchEntryError,
    VelocityBatchResult,
    resolve_acceleration_batch,
    resolve_velocity_batch,
    solve_batch,
)
from taskprio.hierarchy.batch_jax import JAX_MISSING
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping

SIZES = (6, 3, 9)
N = 9
TOL = 1e-9
COMBINATIONS = [("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped")]
INVERSES = {
    "pinv": Pinv(),
    "damped": Damped(damping=0.1),
    "variable": VariableDamping(eps=50.0, lambda_max=0.3),  # always active
    "variable-off": VariableDamping(eps=1e-3, lambda_max=0.3),  # the exact inverse mostly
    "low_isotropic": LowIsotropic(eps=50.0, lambda_max=0.3, beta=0.01),
}


def _batch(rng: np.random.Generator, B: int) -> tuple[np.ndarray, np.ndarray]:
    """The mixed batch of test_batch with kappa 1e5 (the backends differ by ~ n eps kappa),
    every fifth problem with levels in metres and milliradians (1e3 and 1e-3 rows)."""
    J, b = mixed_batch(rng, B, smallest=3e-5)
    J[::5, :6] *= 1e3
    J[::5, 6:9] *= 1e-3
    return J, b


def _check_against_reference(
    res: VelocityBatchResult,
    J: np.ndarray,
    b: np.ndarray,
    sizes: tuple[int, ...],
    method: str,
    inverse: object,
    projector: str,
) -> int:
    """Every problem equal to the single reference; returns how many the reference answered."""
    handed = 0
    for i in range(J.shape[0]):
        ref = resolve_velocity(
            levels(J[i], b[i], sizes),
            method=method,
            inverse=inverse,
            projector=projector,
            backend="reference",
        )
        assert ref.backend == "reference"
        scale = max(1.0, float(np.max(np.abs(ref.qdot))))
        assert np.max(np.abs(res.qdot[i] - ref.qdot)) <= TOL * scale, i
        for k, level in enumerate(ref.levels):
            assert res.rank[i, k] == level.rank, (i, k)
            assert abs(res.sigma_min[i, k] - level.sigma_min) <= TOL * max(1.0, level.sigma_min)
            assert abs(res.damping[i, k] - level.damping) <= TOL * max(1.0, level.damping)
        handed += int(res.handed_over[i])
    return handed


@pytest.mark.parametrize("combo", COMBINATIONS, ids=lambda c: "-".join(c))
@pytest.mark.parametrize("inverse", list(INVERSES))
def test_jax_equals_the_reference(combo: tuple[str, str], inverse: str) -> None:
    pytest.importorskip("jax", reason="the jax backend needs jax (the gpu extra)")
    method, projector = combo
    J, b = _batch(np.random.default_rng(11), 30)
    res = resolve_velocity_batch(
        J, b, SIZES, method=method, inverse=INVERSES[inverse], projector=projector, backend="jax"
    )
    assert res.backend == "jax"
    assert res.qdot.shape == (30, N) and res.rank.dtype == np.int64
    handed = _check_against_reference(res, J, b, SIZES, method, INVERSES[inverse], projector)
    if inverse == "low_isotropic":
        assert handed > 0  # the posture's repeated singular value: the reference answers
    else:
        assert handed == 0
    lost = res.rank[:, 0] < 6
    assert lost.any() and (res.sigma_min[lost, 0] == 0.0).all()  # rank-deficient levels


def test_jax_acceleration_and_tall_and_emptylevels() -> None:
    pytest.importorskip("jax", reason="the jax backend needs jax (the gpu extra)")
    rng = np.random.default_rng(12)
    sizes = (2, 0, 7, 4)  # a level without rows, a tall level (7 rows on 5 columns)
    J = rng.normal(size=(6, 13, 5))
    b = rng.normal(size=(6, 13))
    sol = solve_batch(J, b, sizes, (Pinv(),) * 4, method="chiaverini", backend="jax")
    assert sol.backend == "jax"
    assert np.all(sol.sigma_min[:, 1] == np.inf) and np.all(sol.rank[:, 1] == 0)
    on_ref = solve_batch(J, b, sizes, (Pinv(),) * 4, method="chiaverini", backend="reference")
    assert on_ref.backend == "reference"
    assert np.max(np.abs(sol.x - on_ref.x)) <= TOL * max(1.0, float(np.max(np.abs(on_ref.x))))
    assert np.array_equal(sol.rank, on_ref.rank)
    rows = (2, 7, 4)  # the same rows, no empty level: the public acceleration resolver
    acc = resolve_acceleration_batch(J, b, rows, backend="jax")
    assert acc.backend == "jax"
    for i in range(6):
        one = resolve_velocity(levels(J[i], b[i], rows), backend="reference")
        assert np.allclose(acc.qddot[i], one.qdot, rtol=TOL, atol=TOL)


class _Tikhonov:
    """A user inverse policy (no kernel row): the reference answers every problem."""

    def filter(self, s: np.ndarray) -> tuple[np.ndarray, float]:
        return s / (s * s + 0.01), 0.01


def test_jax_hands_user_policies_to_the_reference_and_checks_input() -> None:
    pytest.importorskip("jax", reason="the jax backend needs jax (the gpu extra)")
    J, b = _batch(np.random.default_rng(13), 4)
    res = resolve_velocity_batch(J, b, SIZES, inverse=_Tikhonov(), backend="jax")
    assert res.backend == "reference" and res.handed_over.all()
    assert _check_against_reference(res, J, b, SIZES, "nakamura", _Tikhonov(), "exact") == 4
    bad = J.copy()
    bad[2, 4, 1] = np.nan
    with pytest.raises(BatchEntryError, match=r"J\[2\] has a NaN .* row 4, column 1"):
        resolve_velocity_batch(bad, b, SIZES, backend="jax")
    with pytest.raises(TaskprioError, match="set-based rows") as err:
        solve_batch(J, b, SIZES, (Pinv(),) * 3, modes=np.zeros(b.shape), backend="jax")
    assert str(err.value) == JAX_MODES


def test_missing_jax_names_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    J, b = _batch(np.random.default_rng(14), 2)
    monkeypatch.setitem(sys.modules, "jax", None)  # import jax raises ImportError
    with pytest.raises(TaskprioError) as err:
        resolve_velocity_batch(J, b, SIZES, backend="jax")
    assert str(err.value) == JAX_MISSING and "pip install" in JAX_MISSING
