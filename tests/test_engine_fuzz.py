r"""Property-based comparison of the compiled engine with the reference recursion.

Random stacks: 1 to 4 levels on n = 2..12 unknowns, 1..8 rows per level, each level of one
kind (full rank; rank-deficient with rank 0..m-1, as a product of factors; rows duplicated
from a higher level; rows that are combinations of the higher levels' rows, an exact
algorithmic singularity) at a scale 10^-3..10^3 (matrix and target independently); every
method x projector x inverse the resolvers accept, one policy for all levels or one per level;
with and without an SPD weight (condition number up to 10^3); set-based rows (modes +1/-1,
and rows of other modes that are never kept); and the torque hierarchy with an SPD mass
matrix. Every comparison asserts the backend of both sides: the reference answered
``"reference"``, the engine ``"compiled"`` (only LowIsotropic may hand a stack over, and then
the answer is the reference's, bit for bit).

**Tolerance.** With :math:`\kappa_k = \|\hat J_k\|_F / \sigma^+_k` the condition number
of level k projected onto the null space :math:`Z_{k-1}` of the levels above, relative to
the level's own norm (the projected matrix is formed with round-off of the size of
:math:`\hat J_k`; computed here with NumPy's LAPACK SVD; :math:`\sigma^+_k` the smallest
singular value of :math:`\hat J_k Z_{k-1}` above LOST_DIRECTION_TOL :math:`\|\hat J_k\|_F`),
:math:`K = \max_k \kappa_k` and :math:`r_k` the level's residual,

.. math:: |x - x_{ref}|_\infty \le C\,n\,\epsilon\,\bigl(K\,\mathrm{cond}(W)^{1/2}
          \max(1, |x_{ref}|_\infty) + \sum_k \kappa_k^2 \|r_k\| / \|\hat J_k\|_F\bigr)

(Wedin's first-order bound for least squares, once per level; two backward-stable SVDs
differ by that much), :math:`C` = :data:`SAFETY`. For ``method="chiaverini"``,
:math:`x = \sum_k N_{k-1} y_k` with :math:`y_k = \hat J_k^\# b_k` from the level's *own*
inverse: :math:`\kappa_k` is then the larger of the projected and the own condition number,
and the scale is :math:`\max(1, |x_{ref}|_\infty, \sum_k \|y_k\|)` (a term much larger
than x that the projector mostly cancels keeps its round-off). The diagnostics agree: the
rank exactly, sigma_min to the bound times the level's norm (Weyl), the damping to what that
error of sigma_min changes in the variable damping law. Set-based rows: the same active rows
and x within the bound, except for a candidate within the bound of its activation threshold
(a discrete decision either side may take). With ``projector="damped"`` the recursion
:math:`N_k = N_{k-1} - V_k \mathrm{diag}(\sigma f(\sigma)) V_k^T` is followed instead (a
direction it only damps leaves small singular values to the levels below), and a level's
direction, computed off by :math:`\epsilon\|\hat J_k\|/\sigma`, enters N with the weight
:math:`\sigma f(\sigma)`: there :math:`\kappa_k = \max(1, \|\hat J_k\|_F \max f(\sigma))`
(an extended-precision evaluation of such a stack puts both backends' errors at this size).

The default run draws a fixed, derandomized :data:`CI_EXAMPLES` examples per test (>= 10^3
in all); ``pytest -m fuzz`` draws :data:`FUZZ_EXAMPLES` random ones per test (>= 10^4;
override with ``TASKPRIO_FUZZ_EXAMPLES``).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taskprio.hierarchy import Problem, resolve, resolve_torque
from taskprio.hierarchy.reference import ACTIVATION_TOL, LOST_DIRECTION_TOL
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping
from taskprio.jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled engine needs numba")

EPS = float(np.finfo(float).eps)
#: Safety factor C of the tolerance (module docstring).
SAFETY = 50.0
#: Examples per test in the default run: {velocity: 500, set-based: 250, torque: 250}.
CI_EXAMPLES = {"velocity": 500, "set_based": 250, "torque": 250}
#: Examples per test under ``pytest -m fuzz``.
FUZZ_EXAMPLES = int(os.environ.get("TASKPRIO_FUZZ_EXAMPLES", "10000"))

_COMMON = {
    "deadline": None,
    "database": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
}
CI = settings(derandomize=True, print_blob=True, **_COMMON)
FUZZ = settings(max_examples=FUZZ_EXAMPLES, derandomize=False, print_blob=True, **_COMMON)

COMBINATIONS = (("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped"))
KINDS = ("full", "rank", "duplicate", "combination")


def _pow10(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(10.0 ** rng.uniform(lo, hi))


def _policy(kind: str, rng: np.random.Generator) -> object:
    """A policy of the given kind, its parameters drawn log-uniformly from ``rng``."""
    if kind == "pinv":
        return Pinv()
    if kind == "pinv_rcond":
        return Pinv(rcond=float(rng.choice([0.0, 1e-8, 1e-3])))
    if kind == "damped":
        return Damped(damping=_pow10(rng, -3, 0))
    if kind == "variable":
        return VariableDamping(eps=_pow10(rng, -3, 1), lambda_max=_pow10(rng, -3, 0))
    return LowIsotropic(
        eps=_pow10(rng, -3, 1), lambda_max=_pow10(rng, -3, 0), beta=_pow10(rng, -4, -1)
    )


POLICY_KINDS = ("pinv", "pinv_rcond", "damped", "variable", "isotropic")


def _spd(rng: np.random.Generator, n: int, cond: float) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * np.geomspace(1.0, 1.0 / cond, n)) @ q.T


@st.composite
def stacks(draw: st.DrawFn, set_based: bool = False) -> dict[str, object]:
    """Levels, options, and (set_based) a mode per row. Hypothesis draws the structure
    (sizes, kinds, ranks, method, policy kinds, weight or not); a NumPy generator seeded by
    it draws the entries, scales and policy parameters (cheap to generate)."""
    n = draw(st.integers(2, 12))
    count = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    levels: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(count):
        kind = draw(st.sampled_from(KINDS))
        if kind in ("duplicate", "combination") and not levels:
            kind = "full"
        m = draw(st.integers(1, 8))
        scale, tscale = _pow10(rng, -3, 3), _pow10(rng, -3, 3)
        higher = np.vstack([J for J, _ in levels]) if levels else None
        if kind == "full":
            J = rng.normal(size=(m, n))
        elif kind == "rank":
            r = draw(st.integers(0, min(m, n) - 1))
            J = rng.normal(size=(m, r)) @ rng.normal(size=(r, n))
        elif kind == "duplicate":
            assert higher is not None
            pick = rng.integers(0, higher.shape[0], size=m)
            J = higher[pick] / np.maximum(
                np.linalg.norm(higher[pick], axis=1, keepdims=True), 1e-300
            )
            if rng.random() < 0.5:  # plus a fresh row
                J = np.vstack([J, rng.normal(size=(1, n))])
        else:
            assert higher is not None
            J = rng.normal(size=(m, higher.shape[0])) @ higher
            J = J / max(float(np.linalg.norm(J)), 1e-300)
        levels.append((scale * J, tscale * rng.normal(size=J.shape[0])))
    method, projector = draw(st.sampled_from(COMBINATIONS))
    per_level = draw(st.booleans())
    kinds = st.sampled_from(POLICY_KINDS)
    if per_level:
        pols = [_policy(draw(kinds), rng) for _ in range(count)]
    else:
        pols = [_policy(draw(kinds), rng)] * count
    W = _spd(rng, n, _pow10(rng, 0, 3)) if draw(st.booleans()) else None
    modes = None
    if set_based:
        M = sum(J.shape[0] for J, _ in levels)
        modes = rng.choice(np.array([0, 0, 1, -1, 2], dtype=np.int8), size=M)
    return {
        "levels": levels,
        "method": method,
        "projector": projector,
        "policies": tuple(pols),
        "weight": W,
        "modes": modes,
        "n": n,
    }


def _problem(case: dict[str, object], levels: list[tuple[np.ndarray, np.ndarray]]) -> Problem:
    J = np.vstack([J for J, _ in levels])
    b = np.concatenate([b for _, b in levels])
    return Problem(
        J,
        b,
        tuple(J.shape[0] for J, _ in levels),
        str(case["method"]),
        str(case["projector"]),
        case["policies"],  # type: ignore[arg-type]
        case["weight"],  # type: ignore[arg-type]
        case["modes"],  # type: ignore[arg-type]
    )


def _kappas(
    levels: list[tuple[np.ndarray, np.ndarray]],
    W: np.ndarray | None,
    policies: tuple[object, ...] | None = None,
) -> tuple[list[float], list[float], float]:
    """Per level, the condition number of its projected Jacobian and of its own (module
    docstring), and sum_k |y_k|, y_k = J_k^+ b_k (the Chiaverini terms), all in the metric
    of W, by NumPy's LAPACK SVD. With ``policies`` (the damped projector) the projection is
    the damped one, N_k = N_{k-1} - V diag(sigma f(sigma)) V^T, which is no projector: the
    directions it only damps leave small singular values to the levels below."""
    n = levels[0][0].shape[1]
    Lt = np.eye(n) if W is None else sla.inv(sla.cholesky(W, lower=True)).T
    Z = np.eye(n)
    projected, own, ysum = [], [], 0.0
    for k, (J, b) in enumerate(levels):
        A = J @ Lt
        nrm = float(np.linalg.norm(A))
        if nrm == 0.0:
            projected.append(1.0)
            own.append(1.0)
            continue
        u, s, vt = np.linalg.svd(A, full_matrices=False)
        r = int(np.count_nonzero(s > LOST_DIRECTION_TOL * nrm))
        own.append(float(np.linalg.norm(s[:r])) / float(s[r - 1]) if r else 1.0)
        if r:
            ysum += float(np.linalg.norm((u[:, :r].T @ b) / s[:r]))
        if Z.shape[1] == 0:
            projected.append(1.0)
            continue
        _, s, vt = np.linalg.svd(A @ Z)
        kept = s[s > LOST_DIRECTION_TOL * nrm]
        # ||J_k|| / sigma: J_k N is formed with round-off of the size of J_k, not of J_k N.
        if policies is None:
            projected.append(nrm / float(kept[-1]) if kept.size else 1.0)
            Z = Z @ vt[kept.size :].T
        elif kept.size:
            # The damped projector removes sigma f(sigma) of a direction whose computed
            # vector is off by eps ||J_k|| / sigma: the error is eps ||J_k|| f(sigma).
            f = np.asarray(policies[k].filter(kept)[0])  # type: ignore[attr-defined]
            projected.append(max(1.0, nrm * float(np.max(f))))
            Z = Z - (vt[: kept.size].T * (kept * f)) @ vt[: kept.size]
        else:
            projected.append(1.0)
    return projected, own, ysum


def _tolerance(
    levels: list[tuple[np.ndarray, np.ndarray]],
    W: np.ndarray | None,
    ref: object,
    x: np.ndarray,
    method: str,
    damped: tuple[object, ...] | None = None,
) -> tuple[float, float]:
    """(absolute bound on x, relative bound on the diagnostics) of the module docstring;
    ``damped``: the policies of a damped projector."""
    n = levels[0][0].shape[1]
    kap, own, ysum = _kappas(levels, W, damped)
    scale = max(1.0, float(np.max(np.abs(x))))
    if method == "chiaverini":
        # x = sum_k N_{k-1} y_k: each term has the error of J_k's own inverse, at its size.
        kap = [max(a, b) for a, b in zip(kap, own)]
        scale = max(scale, ysum)
    K = max(kap)
    condw = 1.0 if W is None else float(np.linalg.cond(W))
    res = 0.0
    for k, (J, _) in enumerate(levels):
        r = ref.levels[k].residual  # type: ignore[attr-defined]
        nrm = float(np.linalg.norm(J))
        if nrm > 0.0 and r.size:
            res += kap[k] ** 2 * float(np.linalg.norm(r)) / nrm * condw**0.5
    return SAFETY * n * EPS * (K * condw**0.5 * scale + res), SAFETY * n * EPS * K * condw


def _compare(case: dict[str, object], got: object, ref: object, x: str) -> None:
    levels = case["levels"]
    assert ref.backend == "reference" and ref.handed_over is False  # type: ignore[attr-defined]
    if got.handed_over:  # type: ignore[attr-defined]
        assert any(type(p) is LowIsotropic for p in case["policies"])  # type: ignore[attr-defined]
        assert got.backend == "reference"  # type: ignore[attr-defined]
        np.testing.assert_array_equal(getattr(got, x), getattr(ref, x))
        return
    assert got.backend == "compiled"  # type: ignore[attr-defined]
    xg, xr = getattr(got, x), getattr(ref, x)
    method = str(case["method"])
    damped = case["policies"] if case["projector"] == "damped" else None
    atol, rtol = _tolerance(levels, case["weight"], ref, xr, method, damped)  # type: ignore[arg-type]
    assert np.all(np.isfinite(xg))
    np.testing.assert_allclose(xg, xr, rtol=0.0, atol=atol)
    W = case["weight"]
    n = xr.shape[0]
    Lt = np.eye(n) if W is None else sla.inv(sla.cholesky(W, lower=True)).T  # type: ignore[arg-type]
    for k, (a, b) in enumerate(zip(got.levels, ref.levels)):  # type: ignore[attr-defined]
        assert a.rank == b.rank, f"level {k}"
        # A singular value is accurate to round-off of the matrix's norm (Weyl).
        ds = rtol * max(float(np.linalg.norm(levels[k][0] @ Lt)), 1e-300)  # type: ignore[index]
        assert abs(a.sigma_min - b.sigma_min) <= ds, f"level {k}"
        _check_damping(case["policies"][k], a, b, ds, rtol)  # type: ignore[index]


def _check_damping(policy: object, a: object, b: object, ds: float, rtol: float) -> None:
    """The damping: exact for a constant one; for the variable law lambda^2 =
    (1 - (s/eps)^2) lambda_max^2 of sigma_min, within what an error ds of s changes it."""
    la, lb = a.damping**2, b.damping**2  # type: ignore[attr-defined]
    slack = rtol * lb
    if type(policy) in (VariableDamping, LowIsotropic):
        eps, lmax = policy.eps, policy.lambda_max  # type: ignore[attr-defined]
        s = max(a.sigma_min, b.sigma_min)  # type: ignore[attr-defined]
        if not np.isfinite(s):
            s = 0.0
        slack += 2.0 * ds * (s + ds) * lmax**2 / eps**2 + rtol * lmax**2
    assert abs(la - lb) <= slack


def check_velocity(case: dict[str, object]) -> None:
    p = _problem(case, case["levels"])  # type: ignore[arg-type]
    got, ref = resolve(p, "compiled"), resolve(p, "reference")
    _compare(case, got, ref, "x")
    auto = resolve(p, "auto")
    assert auto.backend == got.backend and auto.handed_over == got.handed_over
    np.testing.assert_array_equal(auto.x, got.x)


def check_set_based(case: dict[str, object]) -> None:
    p = _problem(case, case["levels"])  # type: ignore[arg-type]
    got, ref = resolve(p, "compiled"), resolve(p, "reference")
    modes = case["modes"]
    assert isinstance(modes, np.ndarray)
    other = (modes != 0) & (np.abs(modes) != 1)
    assert not got.active[other].any() and not ref.active[other].any()
    assert got.active[modes == 0].all()
    if got.handed_over:
        _compare(case, got, ref, "x")
        return
    # The activation is a discrete decision: a candidate within the tolerance of its bound
    # may go either way; otherwise both keep the same rows and agree on x.
    offs = p.offsets[1:-1]
    kept = [(J[a], b[a]) for (J, b), a in zip(case["levels"], np.split(ref.active, offs))]  # type: ignore[call-overload]
    damped = case["policies"] if case["projector"] == "damped" else None
    atol = _tolerance(kept, case["weight"], ref, ref.x, str(case["method"]), damped)[0]  # type: ignore[arg-type]
    out = modes * (p.J @ ref.x - p.b)
    near = np.abs(out - ACTIVATION_TOL) <= 10 * atol * max(1.0, float(np.abs(p.J).max()))
    assert got.backend == "compiled" and ref.backend == "reference"
    if np.array_equal(got.active, ref.active):
        np.testing.assert_allclose(got.x, ref.x, rtol=0.0, atol=atol)
        for a, b in zip(got.levels, ref.levels):
            assert a.rank == b.rank
    else:
        assert near[got.active != ref.active].all()
    # No inactive candidate passes its bound outward by more than the tolerance.
    cand = np.abs(modes) == 1
    out_g = modes * (p.J @ got.x - p.b)
    assert np.all(out_g[cand & ~got.active] <= ACTIVATION_TOL + 10 * atol + 1e-12)


def check_torque(case: dict[str, object]) -> None:
    levels = case["levels"]
    n = int(case["n"])  # type: ignore[arg-type]
    rng = np.random.default_rng(n)
    M = case["weight"] if case["weight"] is not None else _spd(rng, n, 10.0)
    h = rng.normal(size=n)
    kw = {"mass_matrix": M, "bias": h, "inverse": list(case["policies"])}  # type: ignore[call-overload]
    got = resolve_torque(levels, backend="compiled", **kw)  # type: ignore[arg-type]
    ref = resolve_torque(levels, backend="reference", **kw)  # type: ignore[arg-type]
    _compare({**case, "weight": M}, got, ref, "qddot")
    if not got.handed_over:
        atol = _tolerance(levels, M, ref, ref.qddot, "nakamura")[0]  # type: ignore[arg-type]
        scale = max(1.0, float(np.linalg.norm(M, 2)))
        np.testing.assert_allclose(got.tau, ref.tau, rtol=0.0, atol=atol * scale + 1e-12)


def _pair(check, strategy, ci_examples: int):  # type: ignore[no-untyped-def]
    """A default-run test (fixed examples) and a ``fuzz`` one (random, FUZZ_EXAMPLES)."""

    @settings(CI, max_examples=ci_examples)
    @given(case=strategy)
    def ci(case: dict[str, object]) -> None:
        check(case)

    @pytest.mark.fuzz
    @FUZZ
    @given(case=strategy)
    def fuzz(case: dict[str, object]) -> None:
        check(case)

    return ci, fuzz


test_velocity, test_velocity_fuzz = _pair(check_velocity, stacks(), CI_EXAMPLES["velocity"])
test_set_based, test_set_based_fuzz = _pair(
    check_set_based, stacks(set_based=True), CI_EXAMPLES["set_based"]
)
test_torque, test_torque_fuzz = _pair(check_torque, stacks(), CI_EXAMPLES["torque"])


def test_example_counts() -> None:
    """>= 10^3 fixed examples in the default run, >= 10^4 per test under -m fuzz."""
    assert sum(CI_EXAMPLES.values()) >= 1000
    assert FUZZ_EXAMPLES >= 10_000 or "TASKPRIO_FUZZ_EXAMPLES" in os.environ
