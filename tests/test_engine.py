r"""The compiled resolver engine against the reference recursion and against first principles.

Written as a review of :mod:`taskprio.hierarchy.engine` (the numba recursion behind
:func:`taskprio.hierarchy.resolve`) and of :mod:`taskprio.hierarchy.reference`:

* **Engine vs reference**, with the backend of both sides asserted (a comparison in which
  both sides took the same path cannot fail): random, rank-deficient, conflicting, selection
  (identity / posture) terminated, ill-conditioned and exactly singular stacks, every
  method x projector x inverse combination the resolvers accept, with and without an SPD
  weight, at velocity, acceleration and torque level; the diagnostics (sigma_min, damping,
  rank, residual) too.
* **Defining properties** checked against independent computations (SciPy's least squares,
  null spaces and closed forms; never the engine itself): priority preservation, minimum
  norm, weighted minimum norm, the Chiaverini sum, the projector rows of ``Solution.removed``.
* **Set-based rows**: engine vs reference, and a replay of the activation rule on an
  independent least-squares solver.
* **Hand-overs**, **bad input**, and the **Stack** on a Panda (compiled tick vs reference over
  a closed-loop trajectory that drives joints into their limit bands; ``Stack.build``).

Well-conditioned stacks agree to :data:`RTOL` = 1e-12 relative to the solution's size.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg as sla

import taskprio
from taskprio.errors import TaskprioError
from taskprio.hierarchy import (
    Problem,
    resolve,
    resolve_acceleration,
    resolve_torque,
    resolve_velocity,
)
from taskprio.hierarchy.problem import BACKENDS, MAX_ENTRY
from taskprio.hierarchy.reference import ACTIVATION_TOL, LOST_DIRECTION_TOL
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping
from taskprio.jit import HAVE_NUMBA
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, JointLimitTask, PositionTask, PostureTask

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled engine needs numba")

Levels = list[tuple[np.ndarray, np.ndarray]]
EPS = float(np.finfo(float).eps)

#: Agreement of engine and reference on well-conditioned stacks, relative to max(1, |x|_inf).
RTOL = 1e-12
#: Agreement of the diagnostics sigma_min and damping (relative, with an absolute floor).
DIAG_RTOL = 1e-10

#: The method x projector pairs the resolvers accept.
COMBINATIONS = [("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped")]
POLICIES: dict[str, object] = {
    "pinv": Pinv(),
    "pinv_rcond": Pinv(rcond=1e-3),
    "damped": Damped(damping=0.1),
    # eps above every singular value of these stacks: the variable damping is always on.
    "variable": VariableDamping(eps=50.0, lambda_max=0.3),
    # eps below every singular value: VariableDamping is the exact pseudo-inverse.
    "variable_off": VariableDamping(eps=1e-9, lambda_max=0.3),
    "low_isotropic": LowIsotropic(eps=50.0, lambda_max=0.3, beta=0.01),
}


# --------------------------------------------------------------------------- stacks
def _random(rng: np.random.Generator, n: int, sizes: Sequence[int]) -> Levels:
    return [(rng.normal(size=(m, n)), rng.normal(size=m)) for m in sizes]


def _rank_deficient(rng: np.random.Generator, n: int) -> Levels:
    """5 rows of rank 2; a level repeating a row of level 1 (same target: consistent); a
    rank-1 level (an outer product); a level with a duplicated row (different target)."""
    a = rng.normal(size=(2, n))
    J1 = rng.normal(size=(5, 2)) @ a
    b1 = rng.normal(size=5)
    J2 = np.vstack([J1[3], rng.normal(size=(2, n))])
    b2 = np.concatenate([[b1[3]], rng.normal(size=2)])
    J3 = np.outer(rng.normal(size=3), rng.normal(size=n))
    r = rng.normal(size=n)
    J4 = np.vstack([r, rng.normal(size=n), r])
    return [(J1, b1), (J2, b2), (J3, rng.normal(size=3)), (J4, rng.normal(size=3))]


def _conflicting(rng: np.random.Generator, n: int) -> Levels:
    """Lower levels asking against higher ones: level 2 repeats two rows of level 1 with other
    targets; level 3 lies entirely in the row space of level 1; level 4 is free."""
    J1 = rng.normal(size=(4, n))
    b1 = rng.normal(size=4)
    J2 = np.vstack([J1[1], J1[2], rng.normal(size=n)])
    b2 = np.array([b1[1] + 1.0, -b1[2], 0.3])
    J3 = rng.normal(size=(3, 4)) @ J1
    return [(J1, b1), (J2, b2), (J3, rng.normal(size=3)), (rng.normal(size=(2, n)), np.ones(2))]


def _selection(n: int, cols: Sequence[int], c: float = 1.0) -> np.ndarray:
    S = np.zeros((len(cols), n))
    S[np.arange(len(cols)), list(cols)] = c
    return S


def _floating_base(rng: np.random.Generator, n: int) -> Levels:
    """Two 6-D feet, a CoM, and a posture on the joints only (a selection of n - 6 rows)."""
    return [*_random(rng, n, [6, 6, 3]), (_selection(n, range(6, n), 0.5), rng.normal(size=n - 6))]


def _lost_posture(rng: np.random.Generator, n: int) -> Levels:
    """Higher levels fix pure joint directions: the posture loses exactly those."""
    J1 = np.zeros((3, n))
    J1[0, 7] = 1.0
    J1[1, 8] = 2.0
    J1[2, 6:] = rng.normal(size=n - 6)
    return [(J1, rng.normal(size=3)), (_selection(n, range(6, n)), rng.normal(size=n - 6))]


def _singular(rng: np.random.Generator, n: int) -> Levels:
    """Exactly singular: a zero level, a kinematic singularity (two equal rows of integers),
    a level that is an integer combination of the higher ones (an algorithmic singularity)."""
    A = rng.integers(-3, 4, size=(3, n)).astype(float)
    J2 = np.vstack([A[0] + A[1], 2.0 * A[2] - A[0]])
    return [
        (np.zeros((2, n)), np.ones(2)),
        (np.vstack([A, A[1]]), rng.normal(size=4)),
        (J2, rng.normal(size=2)),
        (rng.normal(size=(2, n)), rng.normal(size=2)),
    ]


#: Stacks on which no built-in policy hands over (no repeated smallest kept singular value).
STACKS: dict[str, Callable[[np.random.Generator], Levels]] = {
    "random": lambda rng: _random(rng, 9, [6, 3, 9]),
    "random_wide": lambda rng: _random(rng, 30, [6, 6, 3, 10]),
    "large_level": lambda rng: _random(rng, 30, [6, 16, 4]),
    "tall_level": lambda rng: _random(rng, 5, [2, 8]),
    "one_row_levels": lambda rng: _random(rng, 7, [1, 1, 1, 1]),
    "rank_deficient": lambda rng: _rank_deficient(rng, 9),
    "conflicting": lambda rng: _conflicting(rng, 9),
    "singular": lambda rng: _singular(rng, 8),
}
#: Stacks ending in a selection level (identity, posture): the engine's selection path. A
#: selection has repeated singular values, so LowIsotropic hands these over (tested apart).
SELECTION_STACKS: dict[str, Callable[[np.random.Generator], Levels]] = {
    "identity_last": lambda rng: [*_random(rng, 9, [6, 2]), (np.eye(9), rng.normal(size=9))],
    "floating_base": lambda rng: _floating_base(rng, 20),
    "lost_posture": lambda rng: _lost_posture(rng, 14),
    "zero_then_identity": lambda rng: [(np.zeros((3, 6)), np.ones(3)), (np.eye(6), np.ones(6))],
}
SELECTION_POLICIES = [p for p in POLICIES if p != "low_isotropic"]


def _spd(rng: np.random.Generator, n: int, cond: float = 1e2) -> np.ndarray:
    """A random SPD matrix of condition number ``cond``."""
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * np.geomspace(1.0, 1.0 / cond, n)) @ q.T


def _seed(name: str) -> int:
    return sum(map(ord, name))


# --------------------------------------------------------------------------- comparisons
def _assert_engine_equals_reference(
    got: object, ref: object, x_attr: str, atol: float, handed_over: bool = False
) -> None:
    """x, and every level's rank, sigma_min, damping and residual, with the backends."""
    assert ref.backend == "reference" and ref.handed_over is False  # type: ignore[attr-defined]
    assert got.backend == "compiled", "the engine did not answer"  # type: ignore[attr-defined]
    assert got.handed_over is handed_over  # type: ignore[attr-defined]
    x, x_ref = getattr(got, x_attr), getattr(ref, x_attr)
    assert np.all(np.isfinite(x))
    np.testing.assert_allclose(x, x_ref, rtol=0.0, atol=atol)
    assert len(got.levels) == len(ref.levels)  # type: ignore[attr-defined]
    for k, (a, b) in enumerate(zip(got.levels, ref.levels)):  # type: ignore[attr-defined]
        assert a.rank == b.rank, f"level {k}: rank {a.rank} != {b.rank}"
        np.testing.assert_allclose(a.sigma_min, b.sigma_min, rtol=DIAG_RTOL, atol=1e-14)
        np.testing.assert_allclose(a.damping, b.damping, rtol=DIAG_RTOL, atol=1e-14)
        assert a.residual.shape == b.residual.shape
        np.testing.assert_allclose(a.residual, b.residual, rtol=0.0, atol=100 * atol)


def _scale(x: np.ndarray) -> float:
    return max(1.0, float(np.max(np.abs(x))))


def _both(fn: Callable[..., object], levels: Levels, **kw: object) -> tuple[object, object]:
    return fn(levels, backend="compiled", **kw), fn(levels, backend="reference", **kw)


# --------------------------------------------------------------------------- engine vs reference
# One test per stack x inverse; the three method x projector pairs are looped inside (the
# failure message names the pair).
def _each_combination(
    fn: Callable[..., object], levels: Levels, x_attr: str, rtol: float, **kw: object
) -> None:
    for method, projector in COMBINATIONS:
        got, ref = _both(fn, levels, method=method, projector=projector, **kw)
        try:
            _assert_engine_equals_reference(got, ref, x_attr, rtol * _scale(getattr(ref, x_attr)))
        except AssertionError as e:
            raise AssertionError(f"method={method}, projector={projector}: {e}") from e


@pytest.mark.parametrize("inverse", list(POLICIES))
@pytest.mark.parametrize("stack", list(STACKS))
def test_velocity_engine_equals_reference(stack: str, inverse: str) -> None:
    levels = STACKS[stack](np.random.default_rng(_seed(stack)))
    _each_combination(resolve_velocity, levels, "qdot", RTOL, inverse=POLICIES[inverse])
    # "auto" is the engine here too.
    auto = resolve_velocity(levels, inverse=POLICIES[inverse])
    assert auto.backend == "compiled" and not auto.handed_over
    got = resolve_velocity(levels, inverse=POLICIES[inverse], backend="compiled")
    np.testing.assert_array_equal(auto.qdot, got.qdot)


@pytest.mark.parametrize("inverse", SELECTION_POLICIES)
@pytest.mark.parametrize("stack", list(SELECTION_STACKS))
def test_selection_levels_engine_equals_reference(stack: str, inverse: str) -> None:
    levels = SELECTION_STACKS[stack](np.random.default_rng(_seed(stack)))
    _each_combination(resolve_velocity, levels, "qdot", RTOL, inverse=POLICIES[inverse])


@pytest.mark.parametrize("inverse", list(POLICIES))
@pytest.mark.parametrize("stack", ["random", "rank_deficient", "conflicting", "singular"])
def test_weighted_acceleration_engine_equals_reference(stack: str, inverse: str) -> None:
    rng = np.random.default_rng(_seed(stack) + 1)
    levels = STACKS[stack](rng)
    W = _spd(rng, levels[0][0].shape[1])
    # The weight's triangular solves add cond(L) = 10 to the round-off.
    kw = {"inverse": POLICIES[inverse], "weight": W}
    _each_combination(resolve_acceleration, levels, "qddot", 10 * RTOL, **kw)


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("inverse", ["pinv", "damped", "variable"])
def test_selection_weighted_and_unweighted_acceleration(inverse: str, weighted: bool) -> None:
    rng = np.random.default_rng(7)
    levels = _floating_base(rng, 16)
    W = _spd(rng, 16) if weighted else None
    kw = {"inverse": POLICIES[inverse], "weight": W}
    _each_combination(resolve_acceleration, levels, "qddot", 10 * RTOL, **kw)


@pytest.mark.parametrize("inverse", list(POLICIES))
@pytest.mark.parametrize("stack", list(STACKS))
def test_torque_engine_equals_reference(stack: str, inverse: str) -> None:
    """resolve_torque with a random SPD mass matrix: tau and qddot, and the diagnostics."""
    rng = np.random.default_rng(_seed(stack) + 2)
    levels = STACKS[stack](rng)
    n = levels[0][0].shape[1]
    M, h = _spd(rng, n, cond=1e2), rng.normal(size=n)
    kw = {"mass_matrix": M, "bias": h, "inverse": POLICIES[inverse]}
    got, ref = _both(resolve_torque, levels, **kw)
    _assert_engine_equals_reference(got, ref, "qddot", 10 * RTOL * _scale(ref.qddot))  # type: ignore[attr-defined]
    tau, tau_ref = got.tau, ref.tau  # type: ignore[attr-defined]
    np.testing.assert_allclose(tau, tau_ref, rtol=0.0, atol=10 * RTOL * _scale(tau_ref))
    # Independently: tau = M qddot + h.
    np.testing.assert_allclose(tau, M @ got.qddot + h, rtol=0.0, atol=1e-12 * _scale(tau))  # type: ignore[attr-defined]


def test_per_level_inverses_engine_equals_reference() -> None:
    levels = _floating_base(np.random.default_rng(11), 16)
    inv = [Damped(damping=0.05), "pinv", VariableDamping(eps=50.0, lambda_max=0.2), "pinv"]
    got, ref = _both(resolve_velocity, levels, inverse=inv)
    _assert_engine_equals_reference(got, ref, "qdot", RTOL * _scale(ref.qdot))  # type: ignore[attr-defined]


def test_many_random_stacks_engine_equals_reference() -> None:
    rng = np.random.default_rng(0)
    for _ in range(30):
        n = int(rng.integers(3, 16))
        sizes = [int(rng.integers(1, n + 1)) for _ in range(int(rng.integers(1, 5)))]
        levels = _random(rng, n, sizes)
        for method, projector in COMBINATIONS:
            kw = {"method": method, "projector": projector}
            got, ref = _both(resolve_velocity, levels, **kw)
            _assert_engine_equals_reference(got, ref, "qdot", RTOL * _scale(ref.qdot))  # type: ignore[attr-defined]


@pytest.mark.parametrize(("method", "projector"), COMBINATIONS)
def test_empty_level_and_given_norms_engine_equals_reference(method: str, projector: str) -> None:
    """A level without rows (what a set-based task with no active row leaves) reads
    (inf, 0, 0) and changes nothing; per-level norms (Problem.norms) set the thresholds."""
    rng = np.random.default_rng(47)
    J, b = rng.normal(size=(7, 6)), rng.normal(size=7)
    for pol in (Pinv(), POLICIES["damped"], POLICIES["variable"]):
        p = Problem(J, b, (3, 0, 4), method, projector, (pol,) * 3)
        got, ref = resolve(p, "compiled"), resolve(p, "reference")
        assert got.backend == "compiled" and ref.backend == "reference"
        assert not got.handed_over and not ref.handed_over
        np.testing.assert_allclose(got.x, ref.x, atol=RTOL * _scale(ref.x))
        lv = got.levels[1]
        assert (lv.sigma_min, lv.damping, lv.rank, lv.residual.size) == (np.inf, 0.0, 0, 0)
        without = resolve(Problem(J, b, (3, 4), method, projector, (pol,) * 2), "reference")
        np.testing.assert_allclose(got.x, without.x, atol=RTOL * _scale(ref.x))
        # A norm of 1e12 for level 2 puts its singular values under its floor (1e-10 * 1e12).
        p = Problem(J, b, (3, 4), method, projector, (pol,) * 2, norms=np.array([0.0, 1e12]))
        got, ref = resolve(p, "compiled"), resolve(p, "reference")
        assert got.backend == "compiled" and ref.backend == "reference"
        assert got.levels[1].rank == ref.levels[1].rank == 0
        np.testing.assert_allclose(got.x, ref.x, atol=RTOL * _scale(ref.x))


# --------------------------------------------------------------------------- ill-conditioned
#: Safety factor C of the ill-conditioned tolerance (see the test's docstring).
ILL_SAFETY = 20.0


def _ill_conditioned(rng: np.random.Generator, n: int, rel: float) -> tuple[Levels, float]:
    """Level 1 (6 rows) with singular values (3, 2, 1, 0.5, 0.2, rel * ||J_1||_F), a random
    level and a posture below; returns the levels and kappa_1 = ||J_1||_F / sigma_min."""
    u, _, vt = np.linalg.svd(rng.normal(size=(6, n)), full_matrices=False)
    s = np.array([3.0, 2.0, 1.0, 0.5, 0.2, 0.0])
    s[-1] = rel * float(np.linalg.norm(s))
    J1 = (u * s) @ vt
    kappa = float(np.linalg.norm(J1)) / float(s[-1])
    levels = [(J1, rng.normal(size=6)), (rng.normal(size=(3, n)), rng.normal(size=3))]
    return [*levels, (2.0 * np.eye(n), np.ones(n))], kappa


@pytest.mark.parametrize("inverse", ["pinv", "damped", "variable", "variable_off"])
@pytest.mark.parametrize("rel", [1e-4, 1e-6, 1e-8])
def test_ill_conditioned_within_documented_tolerance(rel: float, inverse: str) -> None:
    r"""A level with a singular value 1e-4..1e-8 of its norm is kept by the engine (no
    hand-over: rank 6, sigma_min its value) and agrees with the reference within

    .. math:: |x - x_{ref}|_\infty \le C\,\epsilon\,\bigl(\kappa\,\max(1, |x_{ref}|_\infty)
              + \kappa'^2 \|r_1\| / \|J_1\|_F\bigr),

    :math:`\kappa = \|J_1\|_F / \sigma_{min}(J_1)` (1e4..1e8), :math:`r_1` the level's
    residual, :math:`\kappa' = \|J_1\|_F \max_i f(\sigma_i)` the condition of the level's
    filtered inverse (:math:`\kappa` for Pinv, about :math:`\|J_1\|_F / 2\lambda` for a
    damped one, whose residual is not a least-squares one), C = ``ILL_SAFETY`` = 20. This is
    Wedin's first-order bound for the least-squares solution of a perturbed matrix: two
    backward-stable SVDs of the same level are exact for matrices :math:`\epsilon\|J_1\|`
    apart, so the smallest direction turns by
    :math:`\epsilon\kappa`, the inverted component changes by :math:`\epsilon\kappa` relative
    to :math:`|x|` (itself about :math:`\kappa |b|/\|J\|`), and a residual adds the
    :math:`\epsilon\kappa^2` term. The projector handed to the lower levels turns by the same
    :math:`\epsilon\kappa`, which moves their (well-conditioned) steps by that much relative
    to their size <= |x|. The looser :math:`\epsilon\kappa^2|x|` would be vacuous at
    :math:`\kappa = 10^8` (:math:`\epsilon\kappa^2 \approx 2`); the bound used here is at
    most 5e-7 relative (asserted), and the engine meets it with a margin of about 50 (measured
    :math:`|dx| \le 0.5\,\epsilon\kappa|x|` over 20 seeds). The rank, sigma_min and
    damping of every level agree too (relative :math:`C\epsilon\kappa`).
    """
    rng = np.random.default_rng(3)
    levels, kappa = _ill_conditioned(rng, 9, rel)
    for method, projector in COMBINATIONS:
        kw = {"method": method, "inverse": POLICIES[inverse], "projector": projector}
        got, ref = _both(resolve_velocity, levels, **kw)
        assert got.backend == "compiled" and not got.handed_over  # type: ignore[attr-defined]
        assert ref.backend == "reference" and not ref.handed_over  # type: ignore[attr-defined]
        x, x_ref = got.qdot, ref.qdot  # type: ignore[attr-defined]
        r1 = float(np.linalg.norm(ref.levels[0].residual))  # type: ignore[attr-defined]
        J1n = float(np.linalg.norm(levels[0][0]))
        s1 = np.linalg.svd(levels[0][0], compute_uv=False)
        k_eff = J1n * float(np.max(POLICIES[inverse].filter(s1)[0]))  # type: ignore[attr-defined]
        assert k_eff <= kappa * (1 + 1e-12)
        tol = ILL_SAFETY * EPS * (kappa * _scale(x_ref) + k_eff**2 * r1 / J1n)
        assert tol <= 5e-7 * _scale(x_ref)  # the bound is not vacuous
        assert np.max(np.abs(x - x_ref)) <= tol, (method, projector)
        for a, b in zip(got.levels, ref.levels):  # type: ignore[attr-defined]
            assert a.rank == b.rank
            np.testing.assert_allclose(a.sigma_min, b.sigma_min, rtol=ILL_SAFETY * EPS * kappa)
            np.testing.assert_allclose(a.damping, b.damping, rtol=ILL_SAFETY * EPS * kappa)
        # The tiny direction is the level's: kept (rank 6, sigma_min its value), not lost.
        assert got.levels[0].rank == 6  # type: ignore[attr-defined]
        sigma = float(np.linalg.svd(levels[0][0], compute_uv=False)[-1])
        np.testing.assert_allclose(
            got.levels[0].sigma_min,  # type: ignore[attr-defined]
            sigma,
            rtol=ILL_SAFETY * EPS * kappa,
        )


# --------------------------------------------------------------------------- properties
def _null(A: np.ndarray, rcond: float = 1e-10) -> np.ndarray:
    """Orthonormal null-space basis of A (columns), by SciPy, relative to ||A||_F."""
    if A.size == 0:
        return np.eye(A.shape[1])
    nrm = float(np.linalg.norm(A))
    if nrm == 0.0:
        return np.eye(A.shape[1])
    s = sla.svdvals(A)
    return sla.null_space(A, rcond=rcond * nrm / s[0])


def _lexicographic(levels: Levels, rcond: float = 1e-10) -> np.ndarray:
    """Lexicographic least squares with minimum norm, by SciPy: level k minimises
    ||J_k x - b_k|| over the minimisers of the levels above (a basis Z of their null space),
    and the result has the smallest norm among them."""
    n = levels[0][0].shape[1]
    x = np.zeros(n)
    Z = np.eye(n)
    for J, b in levels:
        if Z.shape[1] == 0:
            break
        A = J @ Z
        nrm = max(float(np.linalg.norm(J)), 1e-300)
        if np.linalg.norm(A) > rcond * nrm:
            s = sla.svdvals(A)
            y = sla.lstsq(A, b - J @ x, cond=rcond * nrm / s[0], lapack_driver="gelss")[0]
            x = x + Z @ y
            Z = Z @ _null(A, rcond * nrm / np.linalg.norm(A))
    return x


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("stack", list(STACKS) + list(SELECTION_STACKS))
def test_nakamura_pinv_is_lexicographic_least_squares(stack: str, backend: str) -> None:
    """Pinv + nakamura + exact projector is the minimum-norm lexicographic least-squares
    solution (computed with scipy.linalg.lstsq on explicit null-space bases)."""
    gen = {**STACKS, **SELECTION_STACKS}[stack]
    levels = gen(np.random.default_rng(_seed(stack)))
    res = resolve_velocity(levels, backend=backend)
    assert res.backend == backend and not res.handed_over
    expect = _lexicographic(levels)
    np.testing.assert_allclose(res.qdot, expect, rtol=0.0, atol=1e-9 * _scale(expect))


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize(("method", "projector"), COMBINATIONS[:2])
@pytest.mark.parametrize("inverse", list(POLICIES))
def test_lower_levels_never_move_a_feasible_top_level(
    inverse: str, method: str, projector: str, backend: str
) -> None:
    """Priority preservation with exact projectors: the top level's J_1 x is the same with
    and without the lower levels (which ask against it), for every policy."""
    rng = np.random.default_rng(17)
    n = 9
    levels = _conflicting(rng, n)
    kw = {"method": method, "inverse": POLICIES[inverse], "projector": projector}
    full = resolve_velocity(levels, backend=backend, **kw)
    top = resolve_velocity(levels[:1], backend=backend, **kw)
    assert full.backend == top.backend == backend
    J1, b1 = levels[0]
    np.testing.assert_allclose(J1 @ full.qdot, J1 @ top.qdot, rtol=0.0, atol=1e-12)
    if inverse in ("pinv", "variable_off"):
        np.testing.assert_allclose(J1 @ full.qdot, b1, rtol=0.0, atol=1e-12)  # feasible


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_minimum_norm(backend: str) -> None:
    """A consistent underdetermined stack: x solves every level and lies in the row space of
    the stacked rows (no component along their null space): the minimum-norm solution."""
    rng = np.random.default_rng(23)
    levels = _random(rng, 12, [3, 2, 4])
    J = np.vstack([lv[0] for lv in levels])
    b = np.concatenate([lv[1] for lv in levels])
    res = resolve_velocity(levels, backend=backend)
    assert res.backend == backend and not res.handed_over
    np.testing.assert_allclose(J @ res.qdot, b, atol=1e-12)
    assert np.max(np.abs(sla.null_space(J).T @ res.qdot)) <= 1e-12
    np.testing.assert_allclose(res.qdot, sla.lstsq(J, b)[0], atol=1e-12)


def _weighted_pinv(J: np.ndarray, W: np.ndarray) -> np.ndarray:
    """W^-1 J^T (J W^-1 J^T)^-1 (full row rank J), by scipy.linalg solves."""
    WiJt = sla.solve(W, J.T, assume_a="pos")
    return WiJt @ sla.solve(J @ WiJt, np.eye(J.shape[0]), assume_a="pos")


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_weighted_minimum_norm_closed_form(backend: str) -> None:
    """With a weight W: nakamura on a feasible stack is argmin x^T W x s.t. every level,
    W^-1 J^T (J W^-1 J^T)^-1 b; Chiaverini is J_1^# b_1 + N_1 J_2^# b_2 with the W-weighted
    inverses and N_1 = I - J_1^# J_1 (closed forms, SciPy)."""
    rng = np.random.default_rng(29)
    n = 10
    levels = _random(rng, n, [3, 4])
    W = _spd(rng, n, cond=1e3)
    J = np.vstack([lv[0] for lv in levels])
    b = np.concatenate([lv[1] for lv in levels])
    res = resolve_velocity(levels, weight=W, backend=backend)
    assert res.backend == backend and not res.handed_over
    expect = _weighted_pinv(J, W) @ b
    np.testing.assert_allclose(res.qdot, expect, rtol=0.0, atol=1e-10 * _scale(expect))
    (J1, b1), (J2, b2) = levels
    P1 = _weighted_pinv(J1, W)
    N1 = np.eye(n) - P1 @ J1
    expect_c = P1 @ b1 + N1 @ _weighted_pinv(J2, W) @ b2
    res_c = resolve_velocity(levels, weight=W, method="chiaverini", backend=backend)
    assert res_c.backend == backend
    np.testing.assert_allclose(res_c.qdot, expect_c, rtol=0.0, atol=1e-10 * _scale(expect_c))
    # W-orthogonality of the null-space step (dynamic consistency for W = M).
    dx = res.qdot - resolve_velocity(levels[:1], weight=W, backend=backend).qdot
    np.testing.assert_allclose(J1 @ dx, 0.0, atol=1e-12 * _scale(dx))
    np.testing.assert_allclose(P1.T @ W @ dx, 0.0, atol=1e-10 * _scale(W @ dx))


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("inverse", ["pinv", "damped"])
def test_chiaverini_exact_closed_form(backend: str, inverse: str) -> None:
    """Chiaverini with exact projectors is x = sum_k N_{k-1} J_k^# b_k, N_{k-1} the orthogonal
    projector onto the null space of the stacked [J_1; ...; J_{k-1}] (SciPy null_space)."""
    rng = np.random.default_rng(31)
    n = 9
    levels = _random(rng, n, [3, 2, 3])
    lam = 0.0 if inverse == "pinv" else 0.1
    expect = np.zeros(n)
    for k, (J, b) in enumerate(levels):
        Z = _null(np.vstack([lv[0] for lv in levels[:k]])) if k else np.eye(n)
        inv = J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(J.shape[0]))
        expect += Z @ Z.T @ inv @ b
    res = resolve_velocity(levels, method="chiaverini", inverse=POLICIES[inverse], backend=backend)
    assert res.backend == backend
    np.testing.assert_allclose(res.qdot, expect, rtol=0.0, atol=1e-11 * _scale(expect))


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("stack", ["random", "rank_deficient", "conflicting", "singular"])
def test_removed_rows_are_an_orthonormal_basis_of_the_higher_rows(
    stack: str, backend: str, weighted: bool
) -> None:
    """Exact projector: the rows Q of ``Solution.removed`` are orthonormal (Q Q^T = I, so
    N = I - Q^T Q is idempotent), span exactly the row space of the levels above the last
    (in z = L^T x coordinates with a weight), and every such level is orthogonal to
    N (J_k N = 0)."""
    rng = np.random.default_rng(_seed(stack) + 5)
    levels = STACKS[stack](rng)
    n = levels[0][0].shape[1]
    W = _spd(rng, n) if weighted else None
    sol = resolve(Problem.from_levels(levels, weight=W), backend)
    assert sol.backend == backend and not sol.handed_over
    Q = sol.removed
    np.testing.assert_allclose(Q @ Q.T, np.eye(Q.shape[0]), atol=1e-12)
    N = np.eye(n) - Q.T @ Q
    np.testing.assert_allclose(N @ N, N, atol=1e-12)
    Linv_t = np.eye(n) if W is None else np.linalg.inv(np.linalg.cholesky(W)).T
    higher = np.vstack([J for J, _ in levels[:-1]]) @ Linv_t
    for J, _ in levels[:-1]:
        A = J @ Linv_t
        assert np.max(np.abs(A @ N)) <= 1e-10 * max(1.0, float(np.linalg.norm(A)))
    # Q lies in the row space of the higher levels, with its dimension (their rank).
    rank = int(np.linalg.matrix_rank(higher, tol=1e-9 * np.linalg.norm(higher)))
    R = sla.orth(higher.T)
    assert np.max(np.abs(Q[:rank] - Q[:rank] @ R @ R.T)) <= 1e-10
    assert Q.shape[0] >= rank


def test_removed_rows_agree_between_backends() -> None:
    levels = _random(np.random.default_rng(0), 6, [3, 2, 2])
    problem = Problem.from_levels(levels)
    got, ref = resolve(problem, "compiled"), resolve(problem, "reference")
    assert got.backend == "compiled" and ref.backend == "reference"
    assert got.removed.shape == ref.removed.shape
    np.testing.assert_allclose(got.removed.T @ got.removed, ref.removed.T @ ref.removed, atol=1e-12)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_damped_projector_leak_is_bounded(backend: str) -> None:
    r"""The damped projector leaks a lower level into the one above by at most
    :math:`(\lambda/2)\|y\|`, :math:`y = J_2^\# b_2` (the reference's docstring)."""
    rng = np.random.default_rng(37)
    n, lam = 8, 0.2
    levels = _random(rng, n, [3, 4])
    kw = {"method": "chiaverini", "projector": "damped", "inverse": Damped(damping=lam)}
    full = resolve_velocity(levels, backend=backend, **kw)
    top = resolve_velocity(levels[:1], backend=backend, **kw)
    assert full.backend == top.backend == backend
    J2, b2 = levels[1]
    y = J2.T @ np.linalg.solve(J2 @ J2.T + lam**2 * np.eye(4), b2)
    J1 = levels[0][0]
    leak = np.linalg.norm(J1 @ (full.qdot - top.qdot))
    assert leak <= lam / 2 * np.linalg.norm(y) + 1e-12
    assert leak > 1e-6  # it does leak (not an exact projector)


# --------------------------------------------------------------------------- set-based rows
def _set_problem(
    rng: np.random.Generator, n: int, method: str = "nakamura", projector: str = "exact"
) -> tuple[Problem, np.ndarray]:
    """A joint-limit-like top level of selection rows (+1 upper band, -1 lower band, 0 an
    equality, 2/-2/5 never kept), a random task and a posture below."""
    cols = rng.permutation(n)[:6]
    S = _selection(n, cols)
    bS = rng.uniform(-0.3, 0.3, size=6)
    modes_S = np.array([1, -1, 1, -1, 2, -2], dtype=np.int8)
    J2 = rng.normal(size=(3, n))
    b2 = 3.0 * rng.normal(size=3)
    J3 = rng.normal(size=(2, n))
    J = np.vstack([S, J2, J3])
    b = np.concatenate([bS, b2, rng.normal(size=2)])
    modes = np.concatenate([modes_S, [0, 0, 5], [0, 0]]).astype(np.int8)
    p = Problem(J, b, (6, 3, 2), method, projector, (Pinv(),) * 3, None, modes)
    return p, modes


def _replay_activation(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """The activation rule of Moe et al., replayed on the SciPy lexicographic solver:
    start with the equality rows; solve; add every candidate whose output passes its target
    outward by more than ACTIVATION_TOL; repeat until none does."""
    modes = problem.modes
    assert modes is not None
    active = modes == 0
    offs = problem.offsets
    cand = np.abs(modes) == 1
    while True:
        levels = []
        for k in range(len(problem.sizes)):
            sl = slice(int(offs[k]), int(offs[k + 1]))
            a = active[sl]
            if a.any():
                levels.append((problem.J[sl][a], problem.b[sl][a]))
        x = _lexicographic(levels)
        viol = cand & ~active & (modes * (problem.J @ x - problem.b) > ACTIVATION_TOL)
        if not viol.any():
            return x, active
        active = active | viol


@pytest.mark.parametrize("seed", range(12))
def test_set_based_engine_equals_reference_and_activation_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    problem, modes = _set_problem(rng, 9)
    got, ref = resolve(problem, "compiled"), resolve(problem, "reference")
    assert got.backend == "compiled" and not got.handed_over
    assert ref.backend == "reference" and not ref.handed_over
    np.testing.assert_array_equal(got.active, ref.active)
    np.testing.assert_allclose(got.x, ref.x, rtol=0.0, atol=RTOL * _scale(ref.x))
    for a, b in zip(got.levels, ref.levels):
        assert a.rank == b.rank
        np.testing.assert_allclose(a.residual, b.residual, atol=1e-10)
    # Rows of other modes are never kept; equality rows always are.
    assert not got.active[(modes != 0) & (np.abs(modes) != 1)].any()
    assert got.active[modes == 0].all()
    # No inactive candidate passes its bound outward by more than ACTIVATION_TOL.
    cand = np.abs(modes) == 1
    out = modes * (problem.J @ got.x - problem.b)
    assert np.all(out[cand & ~got.active] <= ACTIVATION_TOL)
    # Every active candidate was needed, in the activation order (independent replay).
    x_rep, act_rep = _replay_activation(problem)
    np.testing.assert_array_equal(got.active, act_rep)
    np.testing.assert_allclose(got.x, x_rep, atol=1e-9 * _scale(x_rep))
    # The residual of the active rows only.
    assert got.levels[0].residual.shape == (int(got.active[:6].sum()),)


def test_set_based_activates_some_and_not_all() -> None:
    """The seeds above are not trivial: over them some candidates activate, some not."""
    seen_on, seen_off = 0, 0
    for seed in range(12):
        problem, modes = _set_problem(np.random.default_rng(seed), 9)
        sol = resolve(problem, "compiled")
        cand = np.abs(modes) == 1
        seen_on += int(np.count_nonzero(sol.active & cand))
        seen_off += int(np.count_nonzero(~sol.active & cand))
    assert seen_on >= 5 and seen_off >= 5


@pytest.mark.parametrize(("method", "projector"), COMBINATIONS)
@pytest.mark.parametrize("inverse", ["damped", "variable", "low_isotropic"])
def test_set_based_engine_equals_reference_every_combination(
    inverse: str, method: str, projector: str
) -> None:
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        p, modes = _set_problem(rng, 9, method, projector)
        pol = POLICIES[inverse]
        p = Problem(p.J, p.b, p.sizes, method, projector, (pol,) * 3, _spd(rng, 9), modes)
        got, ref = resolve(p, "compiled"), resolve(p, "reference")
        assert got.backend == "compiled" and not got.handed_over
        assert ref.backend == "reference"
        np.testing.assert_array_equal(got.active, ref.active)
        np.testing.assert_allclose(got.x, ref.x, atol=10 * RTOL * _scale(ref.x))
        assert not got.active[(modes != 0) & (np.abs(modes) != 1)].any()


def test_rows_of_other_modes_equal_deleting_them() -> None:
    """A row of mode 2, -2 or 5 changes nothing: the solution is that of the problem without
    it (and without any set-based candidate that the replay did not activate)."""
    rng = np.random.default_rng(41)
    problem, modes = _set_problem(rng, 9)
    sol = resolve(problem, "compiled")
    assert sol.backend == "compiled"
    keep = (modes == 0) | ((np.abs(modes) == 1) & sol.active)
    offs = problem.offsets
    levels = []
    for k in range(3):
        sl = slice(int(offs[k]), int(offs[k + 1]))
        if keep[sl].any():
            levels.append((problem.J[sl][keep[sl]], problem.b[sl][keep[sl]]))
    direct = resolve_velocity(levels, backend="reference")
    np.testing.assert_allclose(sol.x, direct.qdot, atol=1e-12)


# --------------------------------------------------------------------------- hand-overs
class _Halved:
    """A user policy: any object with ``filter(s) -> (f, lam2)``."""

    def filter(self, s: np.ndarray) -> tuple[np.ndarray, float]:
        f = np.zeros_like(s)
        keep = s > 1e-12 * s[0] if s.size else s > 0
        f[keep] = 0.5 / s[keep]
        return f, 0.0


def test_user_policy_is_handed_over() -> None:
    levels = _random(np.random.default_rng(5), 7, [3, 7])
    auto = resolve_velocity(levels, inverse=_Halved())
    assert auto.backend == "reference" and auto.handed_over is True
    compiled = resolve_velocity(levels, inverse=_Halved(), backend="compiled")
    assert compiled.backend == "reference" and compiled.handed_over is True
    ref = resolve_velocity(levels, inverse=_Halved(), backend="reference")
    assert ref.backend == "reference" and ref.handed_over is False
    np.testing.assert_array_equal(auto.qdot, ref.qdot)
    # Independently: level 1 alone gets half of its minimum-norm step.
    one = resolve_velocity(levels[:1], inverse=_Halved())
    np.testing.assert_allclose(one.qdot, 0.5 * np.linalg.pinv(levels[0][0]) @ levels[0][1])


def test_user_policy_in_one_level_hands_over_the_whole_stack() -> None:
    levels = _random(np.random.default_rng(6), 7, [3, 7])
    res = resolve_velocity(levels, inverse=["pinv", _Halved()])
    assert res.backend == "reference" and res.handed_over is True


def _repeated_smallest(levels: Levels, eps: float) -> bool:
    """Independently (SciPy null spaces): does some level's projected Jacobian J_k Z_{k-1}
    have a repeated smallest kept singular value inside the singular region (< eps)?"""
    n = levels[0][0].shape[1]
    Z = np.eye(n)
    for J, _ in levels:
        if Z.shape[1] == 0:
            break
        A = J @ Z
        s = sla.svdvals(A)
        kept = s[s > LOST_DIRECTION_TOL * np.linalg.norm(J)]
        if kept.size >= 2 and kept[-1] < eps and kept[-2] - kept[-1] <= 1e-8 * kept[-2]:
            return True
        if kept.size:
            Z = Z @ _null(A, LOST_DIRECTION_TOL * np.linalg.norm(J) / s[0])
    return False


HANDOVER_STACKS: dict[str, Callable[[np.random.Generator], Levels]] = {
    **SELECTION_STACKS,
    "identity_under_three_rows": lambda rng: [*_random(rng, 9, [3]), (np.eye(9), np.ones(9))],
    "scaled_identity_alone": lambda rng: [(3.0 * np.eye(5), rng.normal(size=5))],
    "random": STACKS["random"],
}


def test_low_isotropic_hands_over_exactly_on_a_repeated_smallest_value() -> None:
    """LowIsotropic hands over exactly when a level's smallest kept singular value is
    repeated (its "smallest direction" is not unique), as computed independently; otherwise
    the engine answers and equals the reference."""
    li = POLICIES["low_isotropic"]
    expected_counts = {True: 0, False: 0}
    for name, gen in HANDOVER_STACKS.items():
        levels = gen(np.random.default_rng(_seed(name)))
        expect = _repeated_smallest(levels, li.eps)  # type: ignore[attr-defined]
        expected_counts[expect] += 1
        auto = resolve_velocity(levels, inverse=li)
        ref = resolve_velocity(levels, inverse=li, backend="reference")
        assert ref.backend == "reference" and ref.handed_over is False
        assert auto.handed_over is expect, name
        assert auto.backend == ("reference" if expect else "compiled"), name
        np.testing.assert_allclose(auto.qdot, ref.qdot, atol=RTOL * _scale(ref.qdot))
        forced = resolve_velocity(levels, inverse=li, backend="compiled")
        assert forced.handed_over is expect and forced.backend == auto.backend
    assert expected_counts[True] >= 3 and expected_counts[False] >= 2


def test_low_isotropic_identity_level_alone_is_handed_over() -> None:
    li = LowIsotropic(eps=50.0, lambda_max=0.3, beta=0.01)
    res = resolve_velocity([(np.eye(7), np.ones(7))], inverse=li)
    assert res.backend == "reference" and res.handed_over is True
    # Not handed over when the damping law is off (eps below the singular values).
    off = LowIsotropic(eps=1e-3, lambda_max=0.3, beta=0.01)
    res = resolve_velocity([(np.eye(7), np.ones(7))], inverse=off)
    assert res.backend == "compiled" and res.handed_over is False
    np.testing.assert_allclose(res.qdot, np.ones(7) / (1.0 + 1e-4), rtol=1e-14)


def test_backend_reference_never_hands_over() -> None:
    levels = SELECTION_STACKS["identity_last"](np.random.default_rng(0))
    for inv in (_Halved(), POLICIES["low_isotropic"], POLICIES["pinv"]):
        res = resolve_velocity(levels, inverse=inv, backend="reference")
        assert res.backend == "reference" and res.handed_over is False


# --------------------------------------------------------------------------- bad input
def test_unknown_backend_lists_the_backends() -> None:
    assert BACKENDS == ("auto", "reference", "compiled")
    lv = [(np.eye(2), np.zeros(2))]
    for fn in (resolve_velocity, resolve_acceleration):
        with pytest.raises(TaskprioError, match="auto, reference, compiled"):
            fn(lv, backend="gpu")
    with pytest.raises(TaskprioError, match="auto, reference, compiled"):
        resolve_torque(lv, mass_matrix=np.eye(2), bias=np.zeros(2), backend="numba")
    with pytest.raises(TaskprioError, match="auto, reference, compiled"):
        resolve(Problem.from_levels(lv), "fast")
    with pytest.raises(TaskprioError, match="auto, reference, compiled"):
        Stack([PostureTask("p", np.zeros(2))], backend="GPU")


def _with(J: np.ndarray, i: int, j: int, v: float) -> np.ndarray:
    J = J.copy()
    J[i, j] = v
    return J


@pytest.mark.parametrize("backend", list(BACKENDS))
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["J", "b"])
def test_nonfinite_entry_names_level_and_row_in_resolve(
    where: str, bad: float, backend: str
) -> None:
    rng = np.random.default_rng(0)
    levels = _random(rng, 6, [3, 4])
    J = np.vstack([lv[0] for lv in levels])
    b = np.concatenate([lv[1] for lv in levels])
    if where == "J":
        J[5, 2] = bad  # level 1, row 2
    else:
        b[5] = bad
    p = Problem(J, b, (3, 4), policies=(Pinv(), Pinv()), names=("top", "hand"))
    with pytest.raises(TaskprioError) as info:
        resolve(p, backend)
    msg = str(info.value)
    assert "hand" in msg or "levels[1]" in msg, msg  # the level
    assert re.search(r"\brow 2\b", msg), msg  # its row
    assert re.search(r"\bJ\b|Jacobian" if where == "J" else "target", msg), msg
    assert "NaN or infinite" in msg


@pytest.mark.parametrize("where", ["J", "b"])
def test_nonfinite_entry_names_the_level_in_resolve_velocity(where: str) -> None:
    levels = _random(np.random.default_rng(0), 6, [3, 4])
    J, b = levels[1]
    levels[1] = (_with(J, 2, 1, np.nan), b) if where == "J" else (J, np.where(b == b[2], np.inf, b))
    with pytest.raises(TaskprioError, match=r"levels\[1\]"):
        resolve_velocity(levels)
    with pytest.raises(TaskprioError, match=r"levels\[1\]"):
        resolve_torque(levels, mass_matrix=np.eye(6), bias=np.zeros(6))


def test_nonfinite_entry_names_the_row_in_resolve_velocity() -> None:
    levels = _random(np.random.default_rng(0), 6, [3, 4])
    levels[1] = (_with(levels[1][0], 2, 1, np.nan), levels[1][1])
    with pytest.raises(TaskprioError, match=r"levels\[1\].*row 2"):
        resolve_velocity(levels)


@pytest.mark.parametrize("where", ["J", "b"])
def test_entry_above_max_entry_names_the_level(where: str) -> None:
    levels = _random(np.random.default_rng(0), 6, [3, 4])
    J, b = levels[1]
    big = 2.0 * MAX_ENTRY
    levels[1] = (_with(J, 0, 0, big), b) if where == "J" else (J, b * 0 + big)
    what = "J" if where == "J" else "target"
    for fn in (resolve_velocity, resolve_acceleration):
        with pytest.raises(TaskprioError, match=rf"levels\[1\] {what} has an entry"):
            fn(levels)
    with pytest.raises(TaskprioError, match=r"levels\[1\]"):
        resolve_torque(levels, mass_matrix=np.eye(6), bias=np.zeros(6))
    # MAX_ENTRY itself is accepted and the level is not lost.
    levels[1] = (_with(J, 0, 0, MAX_ENTRY), b)
    got, ref = _both(resolve_velocity, levels)
    assert got.backend == "compiled" and ref.backend == "reference"  # type: ignore[attr-defined]
    assert got.levels[1].rank == ref.levels[1].rank >= 1  # type: ignore[attr-defined]


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_resolve_refuses_entries_above_max_entry(backend: str) -> None:
    rng = np.random.default_rng(0)
    J = np.vstack([rng.normal(size=(3, 6)), 1e200 * rng.normal(size=(2, 6))])
    p = Problem(J, np.ones(5), (3, 2), policies=(Pinv(), Pinv()), names=("a", "big"))
    with pytest.raises(TaskprioError, match="big"):
        resolve(p, backend)


def test_mismatched_lower_level_shapes() -> None:
    rng = np.random.default_rng(0)
    J1, b1 = rng.normal(size=(3, 6)), np.ones(3)
    with pytest.raises(TaskprioError, match=r"levels\[1\] J must have 6 columns"):
        resolve_velocity([(J1, b1), (rng.normal(size=(2, 5)), np.ones(2))])
    with pytest.raises(TaskprioError, match=r"levels\[2\] target must have length 2"):
        resolve_velocity([(J1, b1), (J1, b1), (rng.normal(size=(2, 6)), np.ones(3))])
    with pytest.raises(TaskprioError, match=r"levels\[1\] has zero rows"):
        resolve_acceleration([(J1, b1), (np.zeros((0, 6)), np.zeros(0))])
    with pytest.raises(TaskprioError, match=r"levels\[1\]"):
        resolve_torque(
            [(J1, b1), (rng.normal(size=(2, 7)), np.ones(2))],
            mass_matrix=np.eye(6),
            bias=np.zeros(6),
        )
    with pytest.raises(TaskprioError, match="inverse has 1 entries for 2 levels"):
        resolve_velocity([(J1, b1), (J1, b1)], inverse=["pinv"])


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_non_spd_weight(backend: str) -> None:
    rng = np.random.default_rng(0)
    levels = _random(rng, 5, [2, 3])
    q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    indefinite = (q * np.array([3.0, 2.0, 1.0, 0.5, -0.1])) @ q.T
    for W in (-np.eye(5), np.eye(5)[::-1], indefinite, np.zeros((5, 5))):
        with pytest.raises(TaskprioError, match=r"weight must be (symmetric|positive definite)"):
            resolve_velocity(levels, weight=W, backend=backend)
        with pytest.raises(
            TaskprioError, match=r"mass_matrix must be (symmetric|positive definite)"
        ):
            resolve_torque(levels, mass_matrix=W, bias=np.zeros(5), backend=backend)
    with pytest.raises(TaskprioError, match="weight"):
        resolve_acceleration(levels, weight=np.eye(4), backend=backend)
    with pytest.raises(TaskprioError, match="weight"):
        resolve_acceleration(levels, weight=np.full((5, 5), np.nan), backend=backend)


def test_rejected_combination_on_every_backend() -> None:
    levels = _random(np.random.default_rng(0), 5, [2, 5])
    for backend in BACKENDS:
        with pytest.raises(TaskprioError, match="defined for method 'chiaverini' only"):
            resolve_velocity(levels, method="nakamura", projector="damped", backend=backend)
        with pytest.raises(TaskprioError, match="methods are"):
            resolve_velocity(levels, method="x", backend=backend)
        with pytest.raises(TaskprioError, match="projectors are"):
            resolve_velocity(levels, projector="x", backend=backend)


@pytest.mark.parametrize(
    "make",
    [
        lambda: Damped(damping=1e200),
        lambda: VariableDamping(eps=0.1, lambda_max=1e200),
        lambda: LowIsotropic(eps=0.1, lambda_max=0.1, beta=1e200),
    ],
)
def test_damping_whose_square_overflows_is_refused(make: Callable[[], object]) -> None:
    """A damping factor whose square overflows a float (1e200) is refused when the policy is
    built, naming the parameter, instead of a bare OverflowError in a later solve."""
    with pytest.raises(TaskprioError, match=r"(damping|lambda_max|beta) must be <="):
        make()


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_largest_damping_is_solved_finitely(backend: str) -> None:
    """Damped(damping=1e150), the largest accepted: a finite answer (x ~ 0) and the damping
    reported as given, on both backends."""
    levels = _random(np.random.default_rng(0), 6, [3, 6])
    res = resolve_velocity(levels, inverse=Damped(damping=1e150), backend=backend)
    assert res.backend == backend
    assert np.all(np.isfinite(res.qdot)) and np.max(np.abs(res.qdot)) < 1e-100
    assert res.levels[0].damping == pytest.approx(1e150, rel=1e-12)


# --------------------------------------------------------------------------- Stack (Panda)
#: Joint 1 starts in its lower band (the posture pulls it inward), the fingers mid-range.
Q0 = np.array([-2.85, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])


def _panda_stack(robot: taskprio.Robot, backend: str, inverse: object) -> Stack:
    """README's stack with targets beyond the limits: the hand turned by 2.4 rad about its
    axis (joint 7 runs into its upper band), a posture asking the fingers past their upper
    limit and joint 1 back to 0 (inward)."""
    robot.update(Q0)
    hand = robot.frame_transform("panda_hand")
    target = pin.SE3(
        hand.rotation @ pin.exp3(np.array([0.0, 0.0, 2.4])),
        hand.translation + np.array([0.1, 0.0, 0.0]),
    )
    posture = Q0.copy()
    posture[0] = 0.0
    posture[7:] = 0.06
    return Stack(
        [
            JointLimitTask("limits", robot, band=0.1, kp=5.0),
            FrameTask("hand", "panda_hand", target, kp=2.0),
            PositionTask(
                "elbow", "panda_link4", robot.frame_position("panda_link4"), mask=[0, 0, 1]
            ),
            PostureTask("posture", posture, kp=3.0),
        ],
        method="nakamura",
        inverse=inverse,
        backend=backend,
    )


@pytest.mark.parametrize(
    "inverse",
    [VariableDamping(eps=0.04, lambda_max=0.04)],
    ids=["variable"],
)
def test_stack_compiled_tick_equals_reference_over_a_trajectory(
    panda: taskprio.Robot, inverse: object
) -> None:
    """200 closed-loop ticks (driven by the reference) that push joints into their limit
    bands: the compiled tick and the reference agree at every tick (qdot to 1e-9, the same
    active limit rows), each with its backend."""
    fast = _panda_stack(panda, "compiled", inverse)
    slow = _panda_stack(panda, "reference", inverse)
    limits_fast, limits_slow = fast["limits"], slow["limits"]
    q = Q0.copy()
    active_ticks = 0
    inactive_seen = 0
    for _ in range(200):
        panda.update(q)
        res_f = fast.velocity(panda)
        res_s = slow.velocity(panda)
        assert res_f.backend == "compiled" and not res_f.handed_over
        assert res_s.backend == "reference" and not res_s.handed_over
        np.testing.assert_allclose(res_f.qdot, res_s.qdot, rtol=0.0, atol=1e-9)
        # The same active limit rows: the reference's mask (the task's active rows after a
        # reference solve) selects exactly the errors the compiled tick reports.
        mask = limits_slow.active
        # The compiled tick writes its active rows back to its task.
        np.testing.assert_array_equal(limits_fast.active, mask)
        qg = panda.q[limits_slow.guarded_q_indices]
        edge = np.where(
            qg >= limits_slow.upper_edges, limits_slow.upper_edges, limits_slow.lower_edges
        )
        np.testing.assert_allclose(res_f.errors[0], (edge - qg)[mask], rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(res_s.errors[0], (edge - qg)[mask], rtol=0.0, atol=1e-12)
        assert res_f.levels[0].rank == res_s.levels[0].rank == int(mask.sum())
        for a, b in zip(res_f.levels, res_s.levels):
            assert a.rank == b.rank
            np.testing.assert_allclose(a.residual, b.residual, atol=1e-9)
        cand = limits_slow.candidates(panda)
        active_ticks += bool(mask.any())
        inactive_seen += int(np.count_nonzero(cand & ~mask))
        assert limits_fast.guarded_q_indices.tolist() == limits_slow.guarded_q_indices.tolist()
        q = panda.integrate(q, res_s.qdot, 0.01)
    # The trajectory exercised the set-based rows: active at many ticks, and a candidate in
    # its band left inactive at some.
    assert active_ticks >= 50
    assert inactive_seen >= 1
    # The limits held: no guarded joint beyond its limit.
    lo, hi = panda.position_limits
    idx = limits_slow.guarded_q_indices
    assert np.all(q[idx] <= hi[idx] + 1e-6) and np.all(q[idx] >= lo[idx] - 1e-6)


def test_stack_build_is_read_only_and_equals_the_tasks(panda: taskprio.Robot) -> None:
    stack = _panda_stack(panda, "auto", "pinv")
    rng = np.random.default_rng(2)
    lo, hi = panda.position_limits
    q = Q0.copy()
    q[3] = hi[3] - 0.05  # in the upper band of joint 4
    q[0] = lo[0] + 0.02  # in the lower band of joint 1
    panda.update(q, rng.normal(size=panda.nv))
    problem = stack.build(panda)
    for a in (problem.J, problem.b, problem.modes):
        assert a is not None and not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 1.0
    assert problem.names == ("limits", "hand", "elbow", "posture")
    # Each task's rows, from its own evaluate().
    limits = stack["limits"]
    cand = limits.candidates(panda)
    assert cand.sum() == 2
    limits.set_active(cand)
    for t in stack.tasks:
        terms = t.evaluate(panda)
        rows = problem.rows[t.name]
        np.testing.assert_array_equal(problem.J[rows], terms.jacobian)
        np.testing.assert_allclose(
            problem.b[rows], terms.velocity_ref + t.kp * terms.error, rtol=0, atol=1e-15
        )
    # The limit rows: unit rows on the guarded joints in their band, signed +1 / -1.
    rows = problem.rows["limits"]
    sel = limits.guarded_v_indices[cand]
    np.testing.assert_array_equal(problem.J[rows], np.eye(panda.nv)[sel])
    np.testing.assert_array_equal(problem.modes[rows], limits.outward(panda)[cand])
    assert set(problem.modes[rows].tolist()) == {1, -1}
    assert problem.sizes == (2, 6, 1, panda.nv)
    # The problem solves alike on both backends, with the backend said.
    got, ref = resolve(problem, "compiled"), resolve(problem, "reference")
    assert got.backend == "compiled" and ref.backend == "reference"
    np.testing.assert_array_equal(got.active, ref.active)
    np.testing.assert_allclose(got.x, ref.x, atol=RTOL * _scale(ref.x))
    # Acceleration targets: minus the drift, with kd.
    pa = stack.build(panda, acceleration=True)
    for t in stack.tasks:
        terms = t.evaluate(panda)
        np.testing.assert_allclose(
            pa.b[pa.rows[t.name]], t.acceleration_target(terms, panda.v), rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("backend", ["compiled", "auto"])
def test_resolve_of_a_built_problem_without_set_based_rows(
    panda: taskprio.Robot, backend: str
) -> None:
    """The read-only problem of Stack.build without set-based rows solves on the engine
    (the engine's scratch must not be a view of the read-only rows)."""
    panda.update(Q0)
    stack = Stack(
        [
            FrameTask("hand", "panda_hand", panda.frame_transform("panda_hand")),
            PostureTask("posture", Q0),
        ],
        backend=backend,
    )
    problem = stack.build(panda)
    assert problem.modes is None and not problem.J.flags.writeable
    sol = stack.solve(problem)
    assert sol.backend == "compiled"
    ref = resolve(problem, "reference")
    np.testing.assert_allclose(sol.x, ref.x, atol=RTOL * _scale(ref.x))


@pytest.mark.parametrize("kind", ["acceleration", "torque"])
def test_stack_acceleration_and_torque_backends(panda: taskprio.Robot, kind: str) -> None:
    fast = _panda_stack(panda, "compiled", "pinv")
    slow = _panda_stack(panda, "reference", "pinv")
    q = Q0.copy()
    q[3] = panda.position_limits[1][3] - 0.05
    panda.update(q, np.random.default_rng(3).normal(size=panda.nv))
    a = getattr(fast, kind)(panda)
    b = getattr(slow, kind)(panda)
    assert a.backend == "compiled" and b.backend == "reference"
    np.testing.assert_allclose(a.qddot, b.qddot, atol=1e-9 * _scale(b.qddot))
    if kind == "torque":
        np.testing.assert_allclose(a.tau, b.tau, atol=1e-9 * _scale(b.tau))
        M, h = panda.mass_matrix, panda.nonlinear_effects
        np.testing.assert_allclose(a.tau, M @ a.qddot + h, atol=1e-9 * _scale(a.tau))


def test_lost_direction_threshold_is_relative_to_the_level() -> None:
    """A level scaled by 1e-6 keeps its directions (the threshold is per level), and a
    direction below LOST_DIRECTION_TOL of the level's norm is lost on both backends."""
    rng = np.random.default_rng(43)
    levels = _random(rng, 6, [2, 3])
    small = [(levels[0][0], levels[0][1]), (1e-6 * levels[1][0], 1e-6 * levels[1][1])]
    got, ref = _both(resolve_velocity, small)
    _assert_engine_equals_reference(got, ref, "qdot", RTOL * _scale(ref.qdot))  # type: ignore[attr-defined]
    assert got.levels[1].rank == 3  # type: ignore[attr-defined]
    J2 = levels[0][0][:1] * (1 + 0.1 * LOST_DIRECTION_TOL)  # a row of level 1, nearly
    got, ref = _both(resolve_velocity, [levels[0], (J2, np.ones(1))])
    _assert_engine_equals_reference(got, ref, "qdot", RTOL * _scale(ref.qdot))  # type: ignore[attr-defined]
    assert got.levels[1].rank == 0  # type: ignore[attr-defined]
