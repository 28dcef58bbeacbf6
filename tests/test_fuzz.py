r"""Property-based fuzzing of the resolvers and the Stack (issue 9, part 1).

Every property runs twice: a fixed, derandomized subset in the default run (``CI_EXAMPLES``
examples per test, the same examples every time) and a random one under ``pytest -m fuzz``
(``FUZZ_EXAMPLES`` per test, at least 10^4; override with ``TASKPRIO_FUZZ_EXAMPLES``).

**Inputs.** 1 to 8 levels on n = 1..9 unknowns; per level 1..n+2 rows of one of these kinds,
each at a scale 10^-8..10^8 (matrix and target scaled independently): random full rank;
rank-deficient (rank 0..m-1, with some rows exactly zero); near-singular (smallest singular
value 10^-4..10^-16 of the scale); all zero; rows duplicated from a higher level with the same
target (consistent) or another one (conflicting); rows that are combinations of the higher
levels' rows (an exact algorithmic singularity), optionally perturbed by 10^-12..10^-4 (a near
one). Every method x inverse (one policy for all levels or one per level) x projector, with
and without an SPD weight of condition number up to 10^6. Invalid inputs are a valid case
with one thing broken (NaN, inf, complex, wrong shapes, empty, unknown names).

**Invariants.**

1. Valid input never raises and gives a finite result of the right shape.
2. Invalid input raises :class:`~taskprio.errors.TaskprioError` (a ``ValueError``), nothing
   else.
3. Priorities (exact projector; every method; also the torque hierarchy). Let
   :math:`x_i` be the solution of levels 1..i alone and :math:`x_L` that of the whole stack,
   :math:`W = L L^T` the weight (L = I without one), :math:`\hat J_k = J_k L^{-T}`,
   :math:`\Delta z = L^T (x_L - x_i)`. In exact arithmetic :math:`J_i (x_L - x_i) = 0`. In
   floating point two effects remain. (a) A singular value of :math:`\hat J_i N_{i-1}` below
   :math:`\tau \|\hat J_i\|_F` (:math:`\tau` = ``LOST_DIRECTION_TOL``) is treated as zero and
   not removed from the null space, so lower levels may move along it by up to
   :math:`\tau \|\hat J_i\|_F \|\Delta z\|`. (b) A computed right singular vector of a
   projected level :math:`\hat J_k N_{k-1}` with singular value :math:`\sigma` is tilted out
   of the null space of the higher levels by about :math:`\epsilon \|\hat J_k\| / \sigma`
   (the gap to the exact zero singular values is :math:`\sigma`), which every higher level
   sees as :math:`\epsilon\,\kappa\,\|\hat J_i\| \|\Delta z\|` with the *projected condition
   number* :math:`\kappa = \max_k \|\hat J_k\|_F / \sigma^+_k` (:math:`\sigma^+_k` the
   smallest singular value of :math:`\hat J_k N_{k-1}` the resolver keeps, so
   :math:`\kappa \le 1/\tau`). Add the round-off of forming :math:`J_i x` and, with a weight,
   of the triangular solves (relative :math:`\epsilon\,\mathrm{cond}(L)`). The test asserts

   .. math:: \|J_i (x_L - x_i)\| \le \bigl(C(\tau + n \epsilon \kappa) + \eta\bigr)
             \|\hat J_i\|_F \|\Delta z\| + C n \epsilon \|J_i\|_F \,\mathrm{cond}(L)
             \bigl(\|L^{-1}\|_2 \|\Delta z\| + \|x_L\| + \|x_i\|\bigr)

   with the safety factor :math:`C` = ``PRIORITY_SAFETY`` and :math:`\eta` =
   ``PRIORITY_LEAK`` = 1e-6. (c) :math:`\eta` is the one second-order effect: the computed
   :math:`N_{k-1}` is itself off by :math:`\delta_{k-1} \approx n\epsilon
   \sum_{j<k}\kappa_j`, so a direction of :math:`\hat J_k N_{k-1}` with singular value
   :math:`\sigma` is tilted by :math:`\delta_{k-1}\|\hat J_k\|/\sigma` into the higher
   levels' row space, a *product* of conditionings. A resolver must not invert such a
   direction when that tilt is not small: a singular value of :math:`\hat J_k N_{k-1}` at or
   below the round-off :math:`\delta_{k-1}\|\hat J_k\|` of its projector is noise, not a
   direction left free by the higher levels (inverting it moves the joints by
   :math:`\|b_k\|/\delta_{k-1}` in a direction that disturbs every higher level). Keeping
   only :math:`\sigma \ge \delta_{k-1}\|\hat J_k\|/\eta` bounds the tilt by
   :math:`\eta`. In the Chiaverini form a lower level adds :math:`N_{k-1} y_k` with
   :math:`y_k = \hat J_k^\# b_k`, so there :math:`\|\Delta z\|` is replaced by
   :math:`\max(\|\Delta z\|, \sum_{k>i} \|y_k\|)`.
4. Bounded joint speed for damped inverses. A policy's filter is bounded,
   :math:`f(\sigma) \le B`, with :math:`B = 1/(2\lambda)` for ``Damped(damping=lambda)``,
   the documented :math:`B` of ``VariableDamping`` (:math:`1/\epsilon` if
   :math:`\epsilon^2 \le 2\lambda_{max}^2`, else
   :math:`\epsilon / (2\lambda_{max}\sqrt{\epsilon^2 - \lambda_{max}^2})`, about
   :math:`1/(2\lambda_{max})`) and :math:`1/(2\beta)` for ``LowIsotropic`` with
   :math:`\beta > 0` (its smallest direction is damped by more). A projected level adds
   :math:`\Delta_k = (\hat J_k N_{k-1})^\# r_k`, :math:`\|\Delta_k\| \le B_k \|r_k\|`, with
   the residual :math:`r_k = b_k - \hat J_k z_{k-1}` that grows with the higher levels'
   motion; so for ``nakamura`` and the torque hierarchy

   .. math:: \|z\| \le s_L, \qquad s_0 = 0, \quad
             s_k = s_{k-1} + B_k (\|b_k\| + \|\hat J_k\|_2\, s_{k-1}),

   and :math:`\|z_1\| \le B_1 \|b_1\|` exactly for the top level (z = x without a weight,
   :math:`\|z\| = \|x\|_W`; at torque level :math:`\|\ddot q\|_M \le s_L` and
   :math:`\|\tau - h\| \le \|L\|_2 s_L`). For ``chiaverini``,
   :math:`z = \sum_k N_{k-1} \hat J_k^\# b_k` with :math:`\|N_{k-1}\| \le \nu_{k-1}`:
   :math:`\nu = 1` for exact projectors (orthogonal projectors), and for damped ones
   :math:`N_k = N_{k-1} - V_k \mathrm{diag}(\sigma f(\sigma)) V_k^T` with
   :math:`0 \le \sigma f(\sigma) < 1`, so :math:`\nu_k \le \nu_{k-1} + 1`, i.e.
   :math:`\|z\| \le \sum_k k\, B_k \|b_k\|`. (A damped "projector" of a non-projector is
   not PSD: it can have negative eigenvalues, so no sharper a-priori bound holds.)
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taskprio import models
from taskprio.control.torque import stack_torque
from taskprio.errors import TaskprioError
from taskprio.hierarchy import LOST_DIRECTION_TOL, resolve_acceleration, resolve_velocity
from taskprio.hierarchy.torque import resolve_torque
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping
from taskprio.stack import Stack
from taskprio.tasks import (
    ComTask,
    FrameTask,
    JointLimitTask,
    JointTask,
    OrientationTask,
    PositionTask,
    PostureTask,
)

EPS = float(np.finfo(float).eps)

#: Examples per test in the default (CI) run: a fixed, derandomized subset. Each resolver has
#: a validity/priority test and a speed test over valid input and an invalid-input test, so
#: it sees 3 * CI_EXAMPLES >= 10^3 examples; measured < 90 s in all on 2 cores.
CI_EXAMPLES = 400
#: Examples per test under ``pytest -m fuzz`` (>= 10^4 per resolver and per property).
FUZZ_EXAMPLES = int(os.environ.get("TASKPRIO_FUZZ_EXAMPLES", "10000"))
#: Safety factor C of the priority tolerance (module docstring): the constants the
#: first-order perturbation argument leaves out (sums over levels and rows).
PRIORITY_SAFETY = 10.0
#: Relative leak eta a resolver may add by inverting a projected direction close to the
#: round-off of its projector (module docstring, item 3).
PRIORITY_LEAK = 1e-6
#: Relative slack of the speed bounds: they are exact in real arithmetic.
SPEED_RTOL = 1e-9

_COMMON = {
    "deadline": None,
    "database": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
}
CI = settings(max_examples=CI_EXAMPLES, derandomize=True, print_blob=True, **_COMMON)
FUZZ = settings(max_examples=FUZZ_EXAMPLES, derandomize=False, print_blob=True, **_COMMON)

#: The (method, projector) pairs the resolvers accept; nakamura with a damped projector is
#: refused (a TaskprioError, fuzzed as invalid input).
COMBINATIONS = (("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped"))
KINDS = ("full", "rank", "near", "zero", "duplicate", "conflict", "combination")


# --------------------------------------------------------------------------- strategies
def _pow10(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False).map(lambda e: 10.0**e)


@st.composite
def policies(draw: st.DrawFn, damped_only: bool = False) -> object:
    """An inverse policy; ``damped_only``: one with a finite speed gain B."""
    kinds = (
        ("damped", "variable", "isotropic")
        if damped_only
        else (
            "pinv",
            "pinv_rcond",
            "damped",
            "variable",
            "isotropic",
        )
    )
    kind = draw(st.sampled_from(kinds))
    if kind == "pinv":
        return "pinv" if draw(st.booleans()) else Pinv()
    if kind == "pinv_rcond":
        return Pinv(rcond=draw(st.sampled_from([0.0, 1e-15, 1e-8, 1e-3])))
    if kind == "damped":
        lam = draw(_pow10(-8, 8))
        if not damped_only and draw(st.integers(0, 9)) == 0:
            lam = 0.0
        return Damped(damping=lam)
    if kind == "variable":
        return VariableDamping(eps=draw(_pow10(-8, 8)), lambda_max=draw(_pow10(-8, 8)))
    beta = draw(_pow10(-8, 8))
    if not damped_only and draw(st.booleans()):
        beta = 0.0
    return LowIsotropic(eps=draw(_pow10(-8, 8)), lambda_max=draw(_pow10(-8, 8)), beta=beta)


def _orthonormal(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((max(rows, cols), min(rows, cols))))
    return q[:rows] if rows >= cols else q[:cols].T


@st.composite
def level_stacks(draw: st.DrawFn, max_levels: int = 8) -> dict[str, object]:
    """A valid stack of (J_k, b_k), its size and the numpy seed that built the entries."""
    n = draw(st.integers(1, 9))
    count = draw(st.integers(1, max_levels))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    levels: list[tuple[np.ndarray, np.ndarray]] = []
    kinds = []
    for _ in range(count):
        kind = draw(st.sampled_from(KINDS))
        if kind in ("duplicate", "conflict", "combination") and not levels:
            kind = "full"
        kinds.append(kind)
        m = draw(st.integers(1, n + 2))
        scale = draw(_pow10(-8, 8))
        tscale = draw(_pow10(-8, 8))
        if kind == "full":
            J = scale * rng.standard_normal((m, n))
        elif kind == "rank":
            r = draw(st.integers(0, max(min(m, n) - 1, 0)))
            J = scale * rng.standard_normal((m, r)) @ rng.standard_normal((r, n))
            zero = np.asarray(draw(st.lists(st.booleans(), min_size=m, max_size=m)))
            J[zero] = 0.0
        elif kind == "near":
            k = min(m, n)
            s = scale * np.logspace(0.0, -draw(st.floats(4.0, 16.0)), k)
            J = _orthonormal(rng, m, k) @ np.diag(s) @ _orthonormal(rng, k, n)
        elif kind == "zero":
            J = np.zeros((m, n))
        else:
            above = np.vstack([Jh for Jh, _ in levels])
            ab = np.concatenate([bh for _, bh in levels])
            if kind == "combination":
                C = rng.standard_normal((m, above.shape[0]))
                J = C @ above
                if draw(st.booleans()):
                    J = J + draw(_pow10(-12, -4)) * (np.linalg.norm(J) + scale) * (
                        rng.standard_normal((m, n))
                    )
            else:
                rows = rng.integers(0, above.shape[0], size=m)
                J = above[rows].copy()
                if kind == "duplicate":
                    levels.append((J, ab[rows].copy()))
                    continue
        b = tscale * rng.standard_normal(m)
        if draw(st.integers(0, 3)) == 0:
            # A consistent target: reachable by the level alone.
            b = J @ (tscale * rng.standard_normal(n))
        levels.append((J, b))
    return {"n": n, "levels": levels, "kinds": kinds}


@st.composite
def weights(draw: st.DrawFn, n: int) -> np.ndarray:
    """An SPD matrix of condition number up to 10^6 at a scale 10^-4..10^4."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    q = _orthonormal(rng, n, n)
    ev = draw(_pow10(-4, 4)) * np.logspace(0.0, -draw(st.floats(0.0, 6.0)), n)
    w = (q * ev) @ q.T
    return 0.5 * (w + w.T)


@st.composite
def velocity_cases(draw: st.DrawFn, damped_only: bool = False) -> dict[str, object]:
    """Arguments of resolve_velocity / resolve_acceleration (valid)."""
    case = draw(level_stacks())
    count = len(case["levels"])  # type: ignore[arg-type]
    if draw(st.booleans()):
        inverse: object = draw(policies(damped_only))
    else:
        inverse = [draw(policies(damped_only)) for _ in range(count)]
    weight = draw(weights(case["n"])) if draw(st.booleans()) else None  # type: ignore[arg-type]
    method, projector = draw(st.sampled_from(COMBINATIONS))
    return {
        **case,
        "method": method,
        "projector": projector,
        "inverse": inverse,
        "weight": weight,
    }


@st.composite
def torque_cases(draw: st.DrawFn, damped_only: bool = False) -> dict[str, object]:
    """Arguments of resolve_torque (valid)."""
    case = draw(level_stacks())
    n = case["n"]
    count = len(case["levels"])  # type: ignore[arg-type]
    if draw(st.booleans()):
        inverse: object = draw(policies(damped_only))
    else:
        inverse = [draw(policies(damped_only)) for _ in range(count)]
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    bias = draw(_pow10(-8, 8)) * rng.standard_normal(n)
    return {**case, "inverse": inverse, "mass_matrix": draw(weights(n)), "bias": bias}


# --------------------------------------------------------------------------- references
def _policy_list(inverse: object, count: int) -> list[object]:
    if isinstance(inverse, list):
        return inverse
    return [inverse] * count


def speed_gain(policy: object) -> float:
    """The bound B >= f(sigma) of a policy's filter (inf when it has none)."""
    if isinstance(policy, Damped) and policy.damping > 0:
        return 1.0 / (2.0 * policy.damping)
    if isinstance(policy, VariableDamping):
        e2, l2 = policy.eps**2, policy.lambda_max**2
        if e2 <= 2.0 * l2:
            return 1.0 / policy.eps
        return policy.eps / (2.0 * policy.lambda_max * math.sqrt(e2 - l2))
    if isinstance(policy, LowIsotropic) and policy.beta > 0:
        return 1.0 / (2.0 * policy.beta)
    return math.inf


def _chol(weight: np.ndarray | None, n: int) -> np.ndarray:
    return np.eye(n) if weight is None else np.linalg.cholesky(weight)


def _hat(levels: list[tuple[np.ndarray, np.ndarray]], L: np.ndarray) -> list[np.ndarray]:
    """J_k L^{-T} for every level."""
    return [np.linalg.solve(L, J.T).T for J, _ in levels]


def projected_condition(hats: list[np.ndarray]) -> float:
    r"""kappa = max_k ||J^_k||_F / sigma^+_k over the levels (module docstring, item 3).

    sigma^+_k: the smallest singular value of J^_k N_{k-1} above LOST_DIRECTION_TOL
    ||J^_k||_F, with N built from the exact (rank-based) projector of the stacked levels.
    """
    n = hats[0].shape[1]
    N = np.eye(n)
    kappa = 1.0
    for A in hats:
        norm = float(np.linalg.norm(A))
        tol = LOST_DIRECTION_TOL * max(norm, np.finfo(float).tiny)
        _, s, vt = np.linalg.svd(A @ N, full_matrices=False)
        kept = s[s > tol]
        if kept.size:
            kappa = max(kappa, norm / float(kept[-1]))
        V = vt[: kept.size]
        N = N - V.T @ V
    return kappa


def _policy(spec: object) -> object:
    return Pinv() if spec == "pinv" else spec


def assert_priorities(
    levels: list[tuple[np.ndarray, np.ndarray]],
    solve: object,
    weight: np.ndarray | None,
    chiaverini_inverse: object = None,
) -> None:
    r"""Item 3 of the module docstring: level i undisturbed by the levels below it.

    ``chiaverini_inverse``: the inverse argument when the method is ``chiaverini``, whose
    lower levels add :math:`N_{k-1} y_k`, :math:`y_k = \hat J_k^\# b_k`: the round-off of
    N then scales with :math:`\|y_k\|`, not with the projected :math:`\|\Delta z\|`.
    """
    n = levels[0][0].shape[1]
    L = _chol(weight, n)
    hats = _hat(levels, L)
    kappa = projected_condition(hats)
    cond_l = float(np.linalg.cond(L))
    inv_l = float(np.linalg.norm(np.linalg.inv(L), 2))
    x_full = solve(levels)  # type: ignore[operator]
    unprojected = np.zeros(len(levels))
    if chiaverini_inverse is not None:
        pols = _policy_list(chiaverini_inverse, len(levels))
        unprojected = np.array(
            [
                float(np.linalg.norm(_policy(p).compute(A).matrix @ b))  # type: ignore[attr-defined]
                for p, A, (_, b) in zip(pols, hats, levels)
            ]
        )
    for i in range(len(levels) - 1):
        x_i = solve(levels[: i + 1])  # type: ignore[operator]
        J = levels[i][0]
        dx = x_full - x_i
        dz = max(float(np.linalg.norm(L.T @ dx)), float(np.sum(unprojected[i + 1 :])))
        got = float(np.linalg.norm(J @ dx))
        jn = float(np.linalg.norm(J))
        leak = PRIORITY_SAFETY * (LOST_DIRECTION_TOL + n * EPS * kappa) + PRIORITY_LEAK
        rounding = (
            n
            * EPS
            * jn
            * (
                cond_l * inv_l * dz
                + cond_l * (float(np.linalg.norm(x_full)) + float(np.linalg.norm(x_i)))
            )
        )
        bound = leak * float(np.linalg.norm(hats[i])) * dz + PRIORITY_SAFETY * rounding
        assert got <= bound, (
            f"level {i} disturbed by the lower levels: ||J_i (x_L - x_i)|| = {got:.3e} > "
            f"{bound:.3e} (kappa = {kappa:.3e}, ||L^T dx|| = {dz:.3e})"
        )


def _speed_bound_nakamura(hats: list[np.ndarray], bs: list[np.ndarray], gains: list[float]):
    s = 0.0
    for A, b, B in zip(hats, bs, gains):
        s = s + B * (float(np.linalg.norm(b)) + float(np.linalg.norm(A, 2)) * s)
    return s


def _speed_bound_chiaverini(bs: list[np.ndarray], gains: list[float], projector: str) -> float:
    total = 0.0
    for k, (b, B) in enumerate(zip(bs, gains)):
        nu = 1.0 if projector == "exact" else float(k + 1)
        total += nu * B * float(np.linalg.norm(b))
    return total


def _close(got: float, bound: float) -> bool:
    return got <= bound * (1.0 + SPEED_RTOL) + 1e3 * np.finfo(float).tiny


# --------------------------------------------------------------------------- checks
def _check_finite(result: object, n: int, count: int, name: str) -> np.ndarray:
    x = getattr(result, name)
    assert x.shape == (n,)
    assert np.all(np.isfinite(x)), f"{name} not finite: {x}"
    assert len(result.levels) == count  # type: ignore[attr-defined]
    for d in result.levels:  # type: ignore[attr-defined]
        assert np.all(np.isfinite(d.residual))
        assert math.isfinite(d.damping) and d.damping >= 0.0
        assert d.sigma_min >= 0.0
    return x


def check_kinematic(case: dict[str, object], resolver: object, name: str) -> None:
    levels = case["levels"]
    kw = {k: case[k] for k in ("method", "inverse", "projector", "weight")}
    inv = case["inverse"]
    n = int(case["n"])  # type: ignore[call-overload]

    def solve(lv: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        sub = {**kw, "inverse": inv[: len(lv)] if isinstance(inv, list) else inv}
        res = resolver(lv, **sub)  # type: ignore[operator]
        return _check_finite(res, n, len(lv), name)

    solve(levels)  # type: ignore[arg-type]
    if case["projector"] == "exact":
        chi = case["inverse"] if case["method"] == "chiaverini" else None
        assert_priorities(levels, solve, case["weight"], chi)  # type: ignore[arg-type]


def check_kinematic_speed(case: dict[str, object], resolver: object, name: str) -> None:
    levels: list[tuple[np.ndarray, np.ndarray]] = case["levels"]  # type: ignore[assignment]
    n = int(case["n"])  # type: ignore[call-overload]
    kw = {k: case[k] for k in ("method", "inverse", "projector", "weight")}
    res = resolver(levels, **kw)  # type: ignore[operator]
    x = _check_finite(res, n, len(levels), name)
    L = _chol(case["weight"], n)  # type: ignore[arg-type]
    speed = float(np.linalg.norm(L.T @ x))
    gains = [speed_gain(p) for p in _policy_list(case["inverse"], len(levels))]
    bs = [b for _, b in levels]
    if case["method"] == "nakamura":
        bound = _speed_bound_nakamura(_hat(levels, L), bs, gains)
    else:
        bound = _speed_bound_chiaverini(bs, gains, case["projector"])  # type: ignore[arg-type]
    assert _close(speed, bound), f"||x||_W = {speed:.6e} > bound {bound:.6e}"
    # The top level alone: ||x_1||_W <= B_1 ||b_1||, exactly.
    top = resolver(levels[:1], **{**kw, "inverse": _policy_list(kw["inverse"], 1)[0]})  # type: ignore[operator]
    speed1 = float(np.linalg.norm(L.T @ getattr(top, name)))
    bound1 = gains[0] * float(np.linalg.norm(levels[0][1]))
    assert _close(speed1, bound1), f"top level ||x||_W = {speed1:.6e} > {bound1:.6e}"


def check_torque(case: dict[str, object]) -> None:
    levels: list[tuple[np.ndarray, np.ndarray]] = case["levels"]  # type: ignore[assignment]
    n = int(case["n"])  # type: ignore[call-overload]
    M, h, inv = case["mass_matrix"], case["bias"], case["inverse"]

    def solve(lv: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        sub = inv[: len(lv)] if isinstance(inv, list) else inv
        res = resolve_torque(lv, mass_matrix=M, bias=h, inverse=sub)  # type: ignore[arg-type]
        _check_finite(res, n, len(lv), "tau")
        return _check_finite(res, n, len(lv), "qddot")

    solve(levels)
    assert_priorities(levels, solve, M)  # type: ignore[arg-type]


def check_torque_speed(case: dict[str, object]) -> None:
    levels: list[tuple[np.ndarray, np.ndarray]] = case["levels"]  # type: ignore[assignment]
    n = int(case["n"])  # type: ignore[call-overload]
    M, h = case["mass_matrix"], case["bias"]
    res = resolve_torque(levels, mass_matrix=M, bias=h, inverse=case["inverse"])  # type: ignore[arg-type]
    _check_finite(res, n, len(levels), "tau")
    _check_finite(res, n, len(levels), "qddot")
    L = np.linalg.cholesky(M)  # type: ignore[arg-type]
    gains = [speed_gain(p) for p in _policy_list(case["inverse"], len(levels))]
    bound = _speed_bound_nakamura(_hat(levels, L), [b for _, b in levels], gains)
    speed = float(np.linalg.norm(L.T @ res.qddot))
    assert _close(speed, bound), f"||qddot||_M = {speed:.6e} > bound {bound:.6e}"
    force = float(np.linalg.norm(res.tau - h))
    # tau - h = L z; the subtraction loses up to eps ||h||.
    allowed = float(np.linalg.norm(L, 2)) * bound + 4 * EPS * float(np.linalg.norm(h))
    assert _close(force, allowed), f"||tau - h|| = {force:.6e} > bound {allowed:.6e}"


# --------------------------------------------------------------------------- invalid input
CORRUPTIONS = (
    "nan_J",
    "inf_J",
    "nan_b",
    "inf_b",
    "complex_J",
    "b_length",
    "columns",
    "J_1d",
    "J_3d",
    "ragged",
    "zero_rows",
    "zero_columns",
    "empty",
    "not_pair",
    "method",
    "projector",
    "nakamura_damped",
    "inverse_name",
    "inverse_count",
    "weight_nan",
    "weight_asym",
    "weight_indefinite",
    "weight_shape",
)
TORQUE_CORRUPTIONS = (
    *CORRUPTIONS[: CORRUPTIONS.index("method")],
    "inverse_name",
    "inverse_count",
    "mass_nan",
    "mass_asym",
    "mass_indefinite",
    "mass_shape",
    "bias_nan",
    "bias_length",
)


def corrupt(draw: st.DrawFn, case: dict[str, object], what: str) -> dict[str, object]:
    """Break one thing of a valid case (see CORRUPTIONS)."""
    levels = [(J.copy(), b.copy()) for J, b in case["levels"]]  # type: ignore[attr-defined]
    n = int(case["n"])  # type: ignore[call-overload]
    k = draw(st.integers(0, len(levels) - 1))
    J, b = levels[k]
    out = dict(case)
    bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    if what in ("nan_J", "inf_J"):
        J[draw(st.integers(0, J.shape[0] - 1)), draw(st.integers(0, n - 1))] = (
            math.nan if what == "nan_J" else math.copysign(math.inf, draw(st.sampled_from([-1, 1])))
        )
    elif what in ("nan_b", "inf_b"):
        b[draw(st.integers(0, b.size - 1))] = math.nan if what == "nan_b" else math.inf
    elif what == "complex_J":
        J = J + 1j * np.ones_like(J)
    elif what == "b_length":
        b = np.concatenate([b, [1.0]]) if draw(st.booleans()) or b.size == 1 else b[:-1]
    elif what == "columns":
        J = np.hstack([J, np.ones((J.shape[0], 1))])
        if k == 0:
            levels.append((np.ones((1, n)), np.ones(1)))
    elif what == "J_1d":
        J = J.ravel()
    elif what == "J_3d":
        J = J[None]
    elif what == "ragged":
        J = [list(row) for row in J] + [[1.0] * (n + 1)]  # type: ignore[assignment]
    elif what == "zero_rows":
        J, b = np.zeros((0, n)), np.zeros(0)
    elif what == "zero_columns":
        levels = [(np.zeros((Jk.shape[0], 0)), bk) for Jk, bk in levels]
        out["levels"] = levels
        if "weight" in out and out["weight"] is not None:
            out["weight"] = np.zeros((0, 0))
        if "mass_matrix" in out:
            out["mass_matrix"], out["bias"] = np.zeros((0, 0)), np.zeros(0)
        return out
    elif what == "empty":
        out["levels"] = draw(st.sampled_from([[], (), np.zeros((0, 2, 2))]))
        return out
    elif what == "not_pair":
        levels[k] = (J,) if draw(st.booleans()) else (J, b, b)  # type: ignore[assignment]
        out["levels"] = levels
        return out
    elif what == "method":
        out["method"] = draw(st.sampled_from(["", "Nakamura", "lexicographic", "sum"]))
    elif what == "projector":
        out["projector"] = draw(st.sampled_from(["", "Exact", "none", "product"]))
    elif what == "nakamura_damped":
        out["method"], out["projector"] = "nakamura", "damped"
    elif what == "inverse_name":
        out["inverse"] = draw(st.sampled_from(["", "dls", "PINV", "damped"]))
    elif what == "inverse_count":
        out["inverse"] = ["pinv"] * (len(levels) + draw(st.sampled_from([-len(levels), 1, 2])))
    elif what.startswith(("weight", "mass")):
        key = "weight" if what.startswith("weight") else "mass_matrix"
        W = np.eye(n) if out.get(key) is None else np.array(out[key], dtype=float)
        if what.endswith("nan"):
            W[draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))] = bad
        elif what.endswith("asym"):
            W = W + np.triu(np.ones((n, n)), 1) * (1.0 + float(np.max(np.abs(W))))
            if n == 1:
                W = np.ones((1, 2))
        elif what.endswith("indefinite"):
            W = W.copy()
            W[0, 0] = -abs(W[0, 0]) - 1.0
        else:
            W = np.eye(n + 1)
        out[key] = W
    elif what == "bias_nan":
        h = np.array(out["bias"], dtype=float)
        h[0] = bad
        out["bias"] = h
    elif what == "bias_length":
        out["bias"] = np.zeros(n + 1)
    levels[k] = (J, b)
    out["levels"] = levels
    return out


@st.composite
def invalid_velocity_cases(draw: st.DrawFn) -> dict[str, object]:
    case = draw(velocity_cases())
    return corrupt(draw, case, draw(st.sampled_from(CORRUPTIONS)))


@st.composite
def invalid_torque_cases(draw: st.DrawFn) -> dict[str, object]:
    case = draw(torque_cases())
    return corrupt(draw, case, draw(st.sampled_from(TORQUE_CORRUPTIONS)))


def check_invalid_kinematic(case: dict[str, object], resolver: object) -> None:
    kw = {k: case[k] for k in ("method", "inverse", "projector", "weight")}
    with pytest.raises(TaskprioError):
        resolver(case["levels"], **kw)  # type: ignore[operator]


def check_invalid_torque(case: dict[str, object]) -> None:
    with pytest.raises(TaskprioError):
        resolve_torque(
            case["levels"],  # type: ignore[arg-type]
            mass_matrix=case["mass_matrix"],  # type: ignore[arg-type]
            bias=case["bias"],  # type: ignore[arg-type]
            inverse=case["inverse"],  # type: ignore[arg-type]
        )


# --------------------------------------------------------------------------- the Stack
_ROBOT = models.anthropomorphic7()
_FRAMES = ("ee", "elbow", "wrist")


@st.composite
def stack_cases(draw: st.DrawFn) -> dict[str, object]:
    """A robot state and a Stack of 1-8 levels of random tasks."""
    robot = _ROBOT
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    lo, hi = robot.position_limits
    # Some configurations at the limits' bands and at the stretched-arm singularity.
    q = rng.uniform(lo, hi)
    special = draw(st.sampled_from(["random", "stretched", "limits"]))
    if special == "stretched":
        q[[1, 3, 5]] = 0.0
    elif special == "limits":
        q = np.where(rng.random(q.size) < 0.5, lo + 1e-3, hi - 1e-3)
    v = draw(_pow10(-3, 1)) * rng.standard_normal(robot.nv)
    tasks = []
    count = draw(st.integers(1, 8))
    for i in range(count):
        kind = draw(
            st.sampled_from(
                ["position", "orientation", "frame", "posture", "joint", "com", "limits"]
            )
        )
        gains = {"kp": draw(_pow10(-3, 3))}
        frame = draw(st.sampled_from(_FRAMES))
        name = f"t{i}"
        mask = None
        if draw(st.booleans()):
            mask = [bool(x) for x in rng.random(6 if kind == "frame" else 3) < 0.6]
            if not any(mask):
                mask[0] = True
        if kind == "position":
            task = PositionTask(name, frame, rng.uniform(-1, 1, 3), mask=mask, **gains)
        elif kind == "orientation":
            R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
            R = R * np.sign(np.linalg.det(R))
            task = OrientationTask(name, frame, R, mask=mask, **gains)
        elif kind == "frame":
            T = np.eye(4)
            T[:3, :3] = np.linalg.qr(rng.standard_normal((3, 3)))[0]
            T[:3, :3] *= np.sign(np.linalg.det(T[:3, :3]))
            T[:3, 3] = rng.uniform(-1, 1, 3)
            task = FrameTask(name, frame, T, mask=mask, **gains)
        elif kind == "posture":
            task = PostureTask(name, rng.uniform(lo, hi), **gains)
        elif kind == "joint":
            task = JointTask(name, f"joint{rng.integers(1, 8)}", float(rng.uniform(-1, 1)), **gains)
        elif kind == "com":
            task = ComTask(name, rng.uniform(-1, 1, 3), mask=mask, **gains)
        else:
            task = JointLimitTask(name, robot, band=draw(_pow10(-3, -1)), **gains)
        tasks.append(task)
    # Group consecutive tasks into levels.
    grouped: list[list[object]] = []
    for t in tasks:
        if grouped and draw(st.integers(0, 3)) == 0:
            grouped[-1].append(t)
        else:
            grouped.append([t])
    inverse = (
        draw(policies()) if draw(st.booleans()) else [draw(policies()) for _ in range(len(grouped))]
    )
    method, projector = draw(st.sampled_from(COMBINATIONS))
    return {
        "q": q,
        "v": v,
        "levels": grouped,
        "method": method,
        "projector": projector,
        "inverse": inverse,
        "weighted": draw(st.booleans()),
    }


def check_stack(case: dict[str, object]) -> None:
    robot = _ROBOT
    robot.update(case["q"], case["v"])  # type: ignore[arg-type]
    stack = Stack(
        case["levels"],  # type: ignore[arg-type]
        method=case["method"],  # type: ignore[arg-type]
        inverse=case["inverse"],  # type: ignore[arg-type]
        projector=case["projector"],  # type: ignore[arg-type]
    )
    count = len(stack)
    vel = stack.velocity(robot)
    assert vel.qdot.shape == (robot.nv,) and np.all(np.isfinite(vel.qdot))
    assert len(vel.levels) == count and np.all(np.isfinite(vel.error_norms))
    weight = robot.mass_matrix if case["weighted"] else None
    acc = stack.acceleration(robot, weight=weight)
    assert acc.qddot.shape == (robot.nv,) and np.all(np.isfinite(acc.qddot))
    assert len(acc.levels) == count
    for res in (vel, acc):
        for d in res.levels:
            assert np.all(np.isfinite(d.residual)) and math.isfinite(d.damping)
    if case["method"] == "nakamura" and case["projector"] == "exact":
        tor = stack_torque(stack, robot)
        assert np.all(np.isfinite(tor.tau)) and np.all(np.isfinite(tor.qddot))
        assert len(tor.levels) == count
    else:
        with pytest.raises(TaskprioError):
            stack_torque(stack, robot)


# --------------------------------------------------------------------------- the tests
def _pair(check, strategy, ci_examples: int = CI_EXAMPLES):  # type: ignore[no-untyped-def]
    """A CI test (fixed subset) and a ``fuzz`` test (random, FUZZ_EXAMPLES) of one check."""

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


def _velocity(case: dict[str, object]) -> None:
    check_kinematic(case, resolve_velocity, "qdot")


def _acceleration(case: dict[str, object]) -> None:
    check_kinematic(case, resolve_acceleration, "qddot")


def _velocity_speed(case: dict[str, object]) -> None:
    check_kinematic_speed(case, resolve_velocity, "qdot")


def _acceleration_speed(case: dict[str, object]) -> None:
    check_kinematic_speed(case, resolve_acceleration, "qddot")


def _velocity_invalid(case: dict[str, object]) -> None:
    check_invalid_kinematic(case, resolve_velocity)


def _acceleration_invalid(case: dict[str, object]) -> None:
    check_invalid_kinematic(case, resolve_acceleration)


test_velocity_valid, test_velocity_valid_fuzz = _pair(_velocity, velocity_cases())
test_velocity_speed, test_velocity_speed_fuzz = _pair(
    _velocity_speed, velocity_cases(damped_only=True)
)
test_velocity_invalid, test_velocity_invalid_fuzz = _pair(
    _velocity_invalid, invalid_velocity_cases()
)
test_acceleration_valid, test_acceleration_valid_fuzz = _pair(_acceleration, velocity_cases())
test_acceleration_speed, test_acceleration_speed_fuzz = _pair(
    _acceleration_speed, velocity_cases(damped_only=True)
)
test_acceleration_invalid, test_acceleration_invalid_fuzz = _pair(
    _acceleration_invalid, invalid_velocity_cases()
)
test_torque_valid, test_torque_valid_fuzz = _pair(check_torque, torque_cases())
test_torque_speed, test_torque_speed_fuzz = _pair(
    check_torque_speed, torque_cases(damped_only=True)
)
test_torque_invalid, test_torque_invalid_fuzz = _pair(check_invalid_torque, invalid_torque_cases())
test_stack, test_stack_fuzz = _pair(check_stack, stack_cases())


def test_ci_subset_is_large_enough() -> None:
    """Issue 9: >= 10^3 fixed examples per resolver by default, >= 10^4 under -m fuzz."""
    assert 3 * CI_EXAMPLES >= 1000
    assert FUZZ_EXAMPLES >= 10_000 or "TASKPRIO_FUZZ_EXAMPLES" in os.environ
