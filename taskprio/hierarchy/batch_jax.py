r"""The batched recursion in JAX: ``backend="jax"`` of the batch resolvers (GPU or CPU).

This module follows :func:`taskprio.hierarchy.reference.recursion` line by line, in float64
(``jax_enable_x64``), for one problem, and ``jax.vmap`` maps it over the batch; ``jax.jit``
compiles it once per structure (rows per level, columns, method and projector) for the
device JAX runs on (a GPU where ``jax[cuda]`` is installed, else the CPU). It exists for the
GPU: the CPU's batch is the compiled engine's (:mod:`taskprio.hierarchy.batch`). The rules
are the reference's, stated once in :mod:`taskprio.hierarchy.reference`:

* level k of :math:`m_k` rows: :math:`J_k N_{k-1}` decomposed by an SVD; singular values
  below the floor :math:`\max(\text{LOST\_DIRECTION\_TOL}, \nu)\,\|J_k\|_F` are lost to the
  higher levels, those between the floor and the trust threshold
  :math:`\max(\text{LOST\_DIRECTION\_TOL}, \nu / \text{NOISE\_MARGIN})\,\|J_k\|_F` are frozen,
  the others inverted by the level's policy; :math:`\nu` accumulates the projector round-off
  :math:`n \epsilon \|s\|_2 / s_{removed}` of the levels above;
* Nakamura (1987, Eq. 15): :math:`x \leftarrow x + V f(S) U^T (b_k - J_k x)` on the inverted
  directions; Chiaverini (1997, Eq. 16): :math:`x \leftarrow x + N_{k-1} J_k^\# b_k` with the
  policy applied to the SVD of :math:`J_k` above :math:`\text{LOST\_DIRECTION\_TOL}\,\|J_k\|_F`;
* exact projector :math:`N_k = N_{k-1} - V_r^T V_r` over the ``rank`` directions above the
  floor; damped projector :math:`N_k = N_{k-1} - V^T \mathrm{diag}(s f(s)) V` over the
  inverted ones;
* diagnostics per level: :math:`\sigma_{min}` (the last singular value when the level has
  full rank, else 0), the damping :math:`\lambda` and the rank.

Two changes of representation, forced by fixed shapes under ``vmap``: the null space is
kept as the n x n projector N instead of the reference's shrinking basis Z (N = Z Z^T: the
same singular values of :math:`J_k N_{k-1}`, the same kept directions and projector, to
round-off), and the kept directions are masks over the min(m, n) singular values instead of
slices. Low-isotropic damping of a repeated smallest singular value depends on the SVD's
choice of basis (:func:`taskprio.hierarchy.engine.policies.ambiguous`); such problems are
flagged, and the caller answers them with the reference, as the engine does.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
from taskprio.hierarchy.engine.policies import (
    DAMPED,
    DEGENERATE_GAP,
    LOW_ISOTROPIC,
    PINV,
    VARIABLE,
)
from taskprio.hierarchy.reference import LOST_DIRECTION_TOL, NOISE_MARGIN
from taskprio.inverses import DEFAULT_RCOND

Array = NDArray[np.float64]

#: The message of the jax backend where jax does not import.
JAX_MISSING = (
    "backend 'jax' needs the package jax: install it with pip install 'taskprio[gpu]' "
    "(or pip install 'jax>=0.4'; jax[cuda12] for an NVIDIA GPU)"
)

TINY = float(np.finfo(float).tiny)
EPS = float(np.finfo(float).eps)


def jax_module() -> Any:
    """The ``jax`` module with float64 enabled, or a TaskprioError naming the package."""
    try:
        import jax
    except ImportError as e:
        raise TaskprioError(JAX_MISSING) from e
    jax.config.update("jax_enable_x64", True)
    return jax


def _law(jnp: Any, sigma: Any, eps: Any, lambda_max: Any) -> Any:
    """Chiaverini's variable damping law (:func:`taskprio.inverses.variable_damping_sq`)."""
    r = sigma / eps
    return jnp.where(sigma >= eps, 0.0, (1.0 - r * r) * lambda_max * lambda_max)


def _filter(jnp: Any, par: Any, s: Any, used: Any) -> tuple[Any, Any]:
    """(f, lambda^2) of a built-in policy row on the kept values s[:used] (f is 0 beyond).

    As the policies' ``filter`` of :mod:`taskprio.inverses` on ``s[:used]``, and lambda^2 = 0
    when nothing is kept (as the reference sets it). The row's code is data, not a constant
    of the program: all four filters are formed and one is selected, so that one compiled
    program serves every policy.
    """
    code = par[0]
    idx = jnp.arange(s.shape[0])
    keep = idx < used
    last = s[jnp.maximum(used - 1, 0)]  # the smallest kept value

    def pinv(rcond: Any) -> Any:
        ok = keep & (s > rcond * s[0]) & (s[0] > 0.0)
        return jnp.where(ok, 1.0 / jnp.where(ok, s, 1.0), 0.0)

    def damped(den: Any) -> Any:
        ok = keep & (den > 0.0)
        return jnp.where(ok, s / jnp.where(ok, den, 1.0), 0.0)

    fixed2 = par[1] * par[1]  # Damped: lambda^2
    law = _law(jnp, last, par[1], par[2])  # VariableDamping, LowIsotropic: lambda^2
    beta2 = par[3] * par[3]  # LowIsotropic: beta^2
    variable = jnp.where(law == 0.0, pinv(DEFAULT_RCOND), damped(s * s + law))
    low = damped(s * s + beta2 + jnp.where(idx == used - 1, law, 0.0))
    f = jnp.where(
        code == PINV,
        pinv(par[1]),
        jnp.where(
            code == DAMPED, damped(s * s + fixed2), jnp.where(code == VARIABLE, variable, low)
        ),
    )
    lam2 = jnp.where(
        code == PINV,
        0.0,
        jnp.where(code == DAMPED, fixed2, jnp.where(code == VARIABLE, law, beta2 + law)),
    )
    return f, jnp.where(used > 0, lam2, 0.0)


def _ambiguous(jnp: Any, par: Any, s: Any, used: Any) -> Any:
    """:func:`taskprio.hierarchy.engine.policies.ambiguous` on the kept values s[:used]."""
    a = s[jnp.maximum(used - 2, 0)]
    z = s[jnp.maximum(used - 1, 0)]
    return (
        (par[0] == LOW_ISOTROPIC)
        & (used >= 2)
        & (_law(jnp, z, par[1], par[2]) != 0.0)
        & (a - z <= DEGENERATE_GAP * a)
    )


@functools.lru_cache(maxsize=64)
def _program(sizes: tuple[int, ...], n: int, method: str, projector: str) -> Any:
    """The jitted, vmapped recursion of one structure: (J, b, pols) -> (x, diag, ambiguous)."""
    jax = jax_module()
    jnp = jax.numpy
    damped_projector = projector == "damped"

    def one(J: Any, b: Any, pols: Any) -> tuple[Any, Any, Any]:
        x = jnp.zeros(n)
        N = jnp.eye(n)
        noise = jnp.zeros(())
        diags = []
        amb = jnp.zeros((), dtype=bool)
        o = 0
        for k, m in enumerate(sizes):
            if m == 0:
                diags.append(jnp.array([math.inf, 0.0, 0.0]))
                continue
            Jk, bk, par = J[o : o + m], b[o : o + m], pols[k]
            o += m
            norm = jnp.maximum(jnp.sqrt(jnp.sum(Jk * Jk)), TINY)
            floor = jnp.maximum(LOST_DIRECTION_TOL, noise) * norm
            trust = jnp.maximum(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm
            u, s, vt = jnp.linalg.svd(Jk @ N, full_matrices=False)
            rank = jnp.sum(s > floor)
            used = jnp.sum(s > trust)
            f, lam2 = _filter(jnp, par, s, used)
            amb = amb | _ambiguous(jnp, par, s, used)
            if method == "nakamura":
                x = x + vt.T @ (f * (u.T @ (bk - Jk @ x)))
            else:
                uj, sj, vtj = jnp.linalg.svd(Jk, full_matrices=False)
                rj = jnp.sum(sj > LOST_DIRECTION_TOL * norm)
                fj, lam2 = _filter(jnp, par, sj, rj)
                amb = amb | _ambiguous(jnp, par, sj, rj)
                x = x + N @ (vtj.T @ (fj * (uj.T @ bk)))
            # Round-off the projector update leaves, set by the smallest direction it removes.
            removed = used if damped_projector else rank
            smallest = s[jnp.maximum(removed - 1, 0)]
            noise = noise + jnp.where(
                removed > 0,
                n * EPS * jnp.linalg.norm(s) / jnp.where(removed > 0, smallest, 1.0),
                0.0,
            )
            if damped_projector:
                N = N - (vt.T * (s * f)) @ vt
            else:
                N = N - (vt.T * (s > floor)) @ vt
            r = min(m, n)
            sigma = jnp.where(rank == r, s[r - 1], 0.0)
            diags.append(jnp.stack([sigma, jnp.sqrt(lam2), rank.astype(float)]))
        return x, jnp.stack(diags), amb

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))


def solve_batch_jax(
    J: Array,
    b: Array,
    sizes: tuple[int, ...],
    pols: Array,
    method: str,
    projector: str,
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """B problems of one structure by the JAX recursion of the module docstring.

    Args:
        J: stacked rows (B, M, n), finite and at most MAX_ENTRY (checked by the caller).
        b: stacked targets (B, M).
        sizes: rows per level (a level may have none: diagnostics (inf, 0, 0)).
        pols: one kernel policy row per level (L, 4), as
            :func:`taskprio.hierarchy.engine.policies.policy_row` writes them.
        method: ``"nakamura"`` or ``"chiaverini"`` (checked by the caller).
        projector: ``"exact"`` or ``"damped"``.

    Returns:
        x (B, n), the diagnostics (B, L, 3) as (sigma_min, damping, rank), and per problem
        whether low-isotropic damping met a repeated smallest singular value (the reference
        must answer it).

    Raises:
        TaskprioError: jax is not installed (naming the package).
    """
    jax = jax_module()
    run = _program(tuple(sizes), int(J.shape[2]), method, projector)
    x, diag, amb = run(jax.numpy.asarray(J), jax.numpy.asarray(b), jax.numpy.asarray(pols))
    return np.array(x, dtype=np.float64), np.array(diag, dtype=np.float64), np.array(amb)
