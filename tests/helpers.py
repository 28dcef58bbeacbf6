r"""Finite differences on the configuration manifold, shared by the test modules.

Every perturbation goes through ``pin.integrate(model, q, h * e_i)`` (never ``q + h e_i``), so
free flyers, spherical and unbounded joints are moved along their tangent space and the
result is comparable with Pinocchio-style Jacobians (columns indexed by the velocity vector).
Differences are central, so the truncation error is O(h^2).

``model`` arguments accept a ``pin.Model`` or anything with a ``.model`` attribute
(a :class:`taskprio.Robot`).

Typical use::

    from helpers import manifold_jacobian, pose_jacobian  # tests/ is on sys.path (conftest)

    def position(q):
        robot.update(q)
        return robot.frame_position("ee")

    np.testing.assert_allclose(J[:3], manifold_jacobian(position, robot, q), atol=1e-6)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio.robot import FrameName

Array = NDArray[np.float64]

#: Default step: central differences with h = 1e-6 give errors ~ 1e-12 (truncation) + 1e-10
#: (round-off) on quantities of order one.
DEFAULT_STEP = 1e-6

REFERENCE_FRAMES: tuple[FrameName, ...] = ("local_world_aligned", "local", "world")


def _pin_model(model: Any) -> pin.Model:
    return model.model if hasattr(model, "model") else model


def manifold_step(model: Any, q: ArrayLike, direction: ArrayLike, h: float) -> Array:
    r""":math:`q \oplus h\,d` through ``pin.integrate``."""
    m = _pin_model(model)
    return np.asarray(pin.integrate(m, np.asarray(q, float), h * np.asarray(direction, float)))


def manifold_directional(
    f: Callable[[Array], ArrayLike],
    model: Any,
    q: ArrayLike,
    direction: ArrayLike,
    *,
    h: float = DEFAULT_STEP,
) -> Array:
    r"""Central difference :math:`(f(q \oplus h d) - f(q \ominus h d)) / 2h`.

    With ``direction = v`` this is the time derivative of ``f`` along the motion of constant
    velocity v (:math:`\ddot q = 0`), since ``q(t) = integrate(q, t v)``.
    """
    plus = np.asarray(f(manifold_step(model, q, direction, h)), float)
    minus = np.asarray(f(manifold_step(model, q, direction, -h)), float)
    return (plus - minus) / (2.0 * h)


def manifold_second_derivative(
    f: Callable[[Array], ArrayLike],
    model: Any,
    q: ArrayLike,
    direction: ArrayLike,
    *,
    h: float = 1e-4,
) -> Array:
    r""":math:`d^2/dt^2 f(q \oplus t d)` at t = 0 by the three-point formula.

    The default step is larger than for first derivatives: the round-off grows as eps/h^2.
    """
    plus = np.asarray(f(manifold_step(model, q, direction, h)), float)
    mid = np.asarray(f(np.asarray(q, float)), float)
    minus = np.asarray(f(manifold_step(model, q, direction, -h)), float)
    return (plus - 2.0 * mid + minus) / (h * h)


def manifold_jacobian(
    f: Callable[[Array], ArrayLike], model: Any, q: ArrayLike, *, h: float = DEFAULT_STEP
) -> Array:
    r"""Jacobian of ``f`` w.r.t. the tangent space at q: shape ``f(q).shape + (nv,)``.

    Column i is the central difference of ``f`` along :math:`e_i` on the manifold.
    """
    nv = _pin_model(model).nv
    cols = [manifold_directional(f, model, q, e, h=h) for e in np.eye(nv)]
    return np.stack(cols, axis=-1)


def _as_placements(value: pin.SE3 | Sequence[pin.SE3]) -> list[pin.SE3]:
    return [value] if isinstance(value, pin.SE3) else list(value)


def pose_velocity(
    placement: Callable[[Array], pin.SE3 | Sequence[pin.SE3]],
    model: Any,
    q: ArrayLike,
    direction: ArrayLike,
    *,
    frame: str = "local_world_aligned",
    h: float = DEFAULT_STEP,
) -> Array:
    r"""Twist [linear; angular] of the frame(s) ``placement(q)`` moving along ``direction``.

    Computed from the placements at :math:`q \oplus \pm h d` only, with the closed forms of
    each set of coordinates (no Pinocchio action matrices):

    - ``local``: :math:`\log_6(M_0^{-1} M_\pm)`, central difference (the body twist);
    - ``local_world_aligned``: :math:`[\dot p;\ \omega]` with :math:`\dot p` the difference of
      the origins and :math:`\omega` from :math:`\log_3(R_\pm R_0^T)`;
    - ``world``: :math:`[\dot p - \omega \times p;\ \omega]`, the velocity of the body point at
      the world origin.

    Returns:
        shape (6,) for one placement, (k, 6) for a sequence of k.
    """
    if frame not in REFERENCE_FRAMES:
        raise ValueError(f"frame must be one of {REFERENCE_FRAMES}, got {frame!r}")
    single = isinstance(placement(np.asarray(q, float)), pin.SE3)
    m0 = _as_placements(placement(np.asarray(q, float)))
    mp = _as_placements(placement(manifold_step(model, q, direction, h)))
    mm = _as_placements(placement(manifold_step(model, q, direction, -h)))
    out = np.empty((len(m0), 6))
    for k, (a, b, c) in enumerate(zip(m0, mp, mm)):
        if frame == "local":
            out[k] = (pin.log6(a.inverse() * b).vector - pin.log6(a.inverse() * c).vector) / (2 * h)
            continue
        pdot = (b.translation - c.translation) / (2 * h)
        omega = (pin.log3(b.rotation @ a.rotation.T) - pin.log3(c.rotation @ a.rotation.T)) / (
            2 * h
        )
        if frame == "world":
            pdot = pdot - np.cross(omega, a.translation)
        out[k, :3], out[k, 3:] = pdot, omega
    return out[0] if single else out


def pose_jacobian(
    placement: Callable[[Array], pin.SE3 | Sequence[pin.SE3]],
    model: Any,
    q: ArrayLike,
    *,
    frame: str = "local_world_aligned",
    h: float = DEFAULT_STEP,
) -> Array:
    """Frame Jacobian(s) by finite differences: (6, nv), or (k, 6, nv) for k placements.

    See :func:`pose_velocity` for the coordinates of each ``frame``.
    """
    nv = _pin_model(model).nv
    cols = [pose_velocity(placement, model, q, e, frame=frame, h=h) for e in np.eye(nv)]
    return np.stack(cols, axis=-1)
