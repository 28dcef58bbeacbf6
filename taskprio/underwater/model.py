r"""The equations of motion of an articulated underwater robot through its link Jacobians.

For a robot with generalized velocity :math:`\zeta` (Pinocchio's ``v``: for a floating base
:math:`[\nu_0; \dot q_J]`, :math:`\nu_0` the base body twist in the base frame, FRD axes)
and links i with LOCAL frame Jacobians :math:`J_i(q)` (body twist :math:`V_i = J_i \zeta`),
world NED (Pinocchio gravity :math:`[0, 0, +g]`):

.. math::
    M(q) \dot\zeta + C(q, \zeta)\zeta + D(q, \zeta)\zeta + g(q) = \tau

.. math::
    M(q) &= \mathrm{crba}(q) + \textstyle\sum_i J_i^T M_{A,i} J_i, \\
    C(q, \zeta)\zeta &= \mathrm{rnea}(q, \zeta, 0)|_{g=0}
        + \textstyle\sum_i J_i^T \bigl(M_{A,i} (\dot J_i \zeta + \dot\nu_{c,i})
        + \mathrm{crf}(V_{r,i}) M_{A,i} V_{r,i}\bigr), \\
    D(q, \zeta)\zeta &= \textstyle\sum_i J_i^T \bigl(D_{L,i} V_{r,i}
        + D_{Q,i}(|V_{r,i}| \circ V_{r,i}) - w_{strip,i}(V_{r,i})\bigr), \\
    g(q) &= g_{RB}(q) + \textstyle\sum_i J_i^T g_{b,i}(R_i),

with :math:`V_{r,i} = V_i - [R_i^T v_c; 0]`,
:math:`\dot\nu_{c,i} = [\omega_i \times R_i^T v_c - R_i^T \dot v_c; 0]` (the inertial force on
the added mass is :math:`M_A \dot V_r`, Fossen 2011 Eq. 10.1), :math:`g_{RB}` the weights of
the rigid bodies (Pinocchio's generalized gravity) and :math:`g_{b,i}` the buoyancy of
:class:`~taskprio.underwater.parameters.LinkHydro`. Rigid-body terms use the absolute
velocity. The kinetic energy is :math:`T = \tfrac12 \zeta^T M(q) \zeta` and the potential
:math:`U = -\sum_b m_b g\, z_{g,b} + \sum_i B_i z_{b,i}` (z down).

Forward dynamics solves :math:`M(q)\dot\zeta = \tau - b`, :math:`b = C\zeta + D\zeta + g`
(Pinocchio's ``aba`` cannot carry a general 6 x 6 added mass). Interaction between links
is neglected, as in Schmidt-Didlauskies et al. (2018) and From et al. (2014).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.robot import Robot
from taskprio.underwater.current import Current
from taskprio.underwater.parameters import LinkHydro
from taskprio.underwater.thrusters import Thruster

__all__ = ["DynamicsTerms", "UnderwaterModel", "crf", "skew"]

Array = NDArray[np.float64]


def skew(a: Array) -> Array:
    """The cross-product matrix S(a), S(a) b = a x b."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def crf(twist: Array) -> Array:
    r"""Spatial force cross product.

    :math:`\mathrm{crf}(V) = [[S(\omega), 0], [S(v), S(\omega)]]` for :math:`V = [v; \omega]`.
    """
    out = np.zeros((6, 6))
    sw = skew(twist[3:])
    out[:3, :3] = sw
    out[3:, 3:] = sw
    out[3:, :3] = skew(twist[:3])
    return out


def _crf_times(twist: Array, wrench: Array) -> Array:
    """crf(V) w (Pinocchio's motion-force cross product, without forming the matrix)."""
    return np.asarray(pin.Motion(twist).cross(pin.Force(wrench)).vector)


#: Cyclic index permutations of the cross product: (a x b)_k = a_{k+1} b_{k+2} - a_{k+2} b_{k+1}.
_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross_pairs(a: Array, b: Array) -> Array:
    """a_k x b_k row by row for (n, 3) arrays (4 gathers: cheaper than numpy.cross)."""
    return a[:, _NEXT] * b[:, _AFTER] - a[:, _AFTER] * b[:, _NEXT]


def _cross(a: Array, b: Array) -> Array:
    """Cross product a x b of two 3-vectors (numpy.cross costs ~10 us of overhead per call)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


@dataclass(frozen=True)
class DynamicsTerms:
    r"""The terms of :math:`M\dot\zeta + C\zeta + D\zeta + g = \tau` at one state.

    Attributes:
        mass_matrix: M(q) with added mass (nv, nv).
        coriolis: :math:`C(q,\zeta)\zeta` (rigid body and added mass, with current) (nv,).
        damping: :math:`D(q,\zeta)\zeta` (nv,).
        restoring: g(q): weights and buoyancy (nv,).
        thrust: :math:`B(q) u` for the thrust u given to :meth:`UnderwaterModel.terms`
            (zeros without one) (nv,).
    """

    mass_matrix: Array
    coriolis: Array
    damping: Array
    restoring: Array
    thrust: Array

    @property
    def bias(self) -> Array:
        r""":math:`b = C\zeta + D\zeta + g`, so that :math:`M\dot\zeta = \tau - b`."""
        return self.coriolis + self.damping + self.restoring


#: Message of a model whose mass matrix (with added mass) is singular at the neutral pose.
MASSLESS = (
    "underwater model {name!r} has no mass in some direction: its mass matrix with added mass "
    "at the neutral configuration is not positive definite (give every moving body a mass)"
)


def _check_types(
    robot: object, links: object, thrusters: object, current: object, name: object
) -> None:
    """Raise a :class:`TaskprioError` naming the first argument of the wrong type."""
    if not isinstance(robot, Robot):
        raise TaskprioError(f"robot must be a taskprio.Robot, got {type(robot).__name__}")
    for label, items, kind in (("links", links, LinkHydro), ("thrusters", thrusters, Thruster)):
        if isinstance(items, str | bytes) or not isinstance(items, Sequence):
            raise TaskprioError(f"{label} must be a sequence of {kind.__name__}")
        for i, item in enumerate(items):
            if not isinstance(item, kind):
                raise TaskprioError(
                    f"{label}[{i}] must be a {kind.__name__}, got {type(item).__name__}"
                )
    if current is not None and not isinstance(current, Current):
        raise TaskprioError(f"current must be a Current or None, got {type(current).__name__}")
    if name is not None and not isinstance(name, str):
        raise TaskprioError(f"name must be a string or None, got {type(name).__name__}")


class UnderwaterModel:
    r"""A robot of :class:`taskprio.Robot` with per-link hydrodynamics, thrusters and current.

    Args:
        robot: the robot (NED world: its Pinocchio gravity must be :math:`[0, 0, +g]`).
        links: hydrodynamic parameters, each on a frame of the robot.
        thrusters: thrusters, each on a frame of the robot.
        current: ocean current (default none).
        name: label.

    Raises:
        UnknownNameError: a link or thruster frame not in the robot.
        TaskprioError: an argument of the wrong type, a gravity that does not point down the
            world z axis, or a model without mass in some direction (:data:`MASSLESS`: the
            mass matrix with added mass at the neutral configuration is not positive
            definite, so the dynamics have no solution).
    """

    def __init__(
        self,
        robot: Robot,
        links: Sequence[LinkHydro] = (),
        thrusters: Sequence[Thruster] = (),
        *,
        current: Current | None = None,
        name: str | None = None,
    ) -> None:
        _check_types(robot, links, thrusters, current, name)
        grav = np.array(robot.model.gravity.linear, dtype=float)
        if abs(grav[0]) > 1e-12 or abs(grav[1]) > 1e-12 or grav[2] < 0.0:
            raise TaskprioError(
                f"underwater models use the NED world: gravity must be [0, 0, +g], got {grav}"
            )
        self.robot = robot
        self.name = name or robot.name
        self.links = tuple(links)
        self.thrusters = tuple(thrusters)
        self.current = current if current is not None else Current()
        self.gravity_acceleration = float(grav[2])
        self._model = robot.model
        self._data = self._model.createData()
        self._model_ng = robot.model.copy()
        self._model_ng.gravity = pin.Motion.Zero()
        self._data_ng = self._model_ng.createData()
        self._link_ids = [robot.frame_id(link.frame) for link in self.links]
        self._thruster_ids = [robot.frame_id(t.frame) for t in self.thrusters]
        self._thruster_wrenches = (
            np.column_stack([t.wrench for t in self.thrusters])
            if self.thrusters
            else np.zeros((6, 0))
        )
        self._zero = np.zeros(robot.nv)
        # thrusters grouped by frame: one frame Jacobian per frame for B(q)
        groups: dict[int, list[int]] = {}
        for j, fid in enumerate(self._thruster_ids):
            groups.setdefault(fid, []).append(j)
        self._thruster_groups = [
            (fid, np.array(js, dtype=int), self._thruster_wrenches[:, js])
            for fid, js in groups.items()
        ]
        self._stack_links()
        try:
            np.linalg.cholesky(self.mass_matrix(robot.neutral()))
        except np.linalg.LinAlgError:
            raise TaskprioError(MASSLESS.format(name=self.name)) from None

    def _stack_links(self) -> None:
        """Stack the per-link parameters for the vectorized :meth:`terms`."""
        links = self.links
        nl = len(links)
        self._added_mass = np.array([lk.added_mass for lk in links]).reshape(nl, 6, 6)
        self._linear_damping = np.array([lk.linear_damping for lk in links]).reshape(nl, 6, 6)
        self._quadratic_damping = np.array([lk.quadratic_damping for lk in links]).reshape(nl, 6, 6)
        self._buoyancy = np.array([lk.buoyancy for lk in links], dtype=float)
        self._center_b = np.array([lk.center_of_buoyancy for lk in links]).reshape(nl, 3)
        self._has_added_mass = bool(np.any(self._added_mass))
        # [D_L, D_Q] side by side: one batched product with [V_r; |V_r| V_r]
        self._damping_lq = np.concatenate([self._linear_damping, self._quadratic_damping], axis=2)
        self._has_buoyancy = bool(np.any(self._buoyancy))
        owner, points, axis, cn, ca = [], [], [], [], []
        for i, lk in enumerate(links):
            if lk.strips is None:
                continue
            k = lk.strips.points.shape[0]
            owner += [i] * k
            points.append(lk.strips.points)
            axis.append(np.broadcast_to(lk.strips.axis, (k, 3)))
            cn += [lk.strips.normal_coefficient] * k
            ca += [lk.strips.axial_coefficient] * k
        self._strip_owner = np.array(owner, dtype=int)
        self._strip_points = np.vstack(points) if points else np.zeros((0, 3))
        self._strip_axis = np.vstack(axis) if axis else np.zeros((0, 3))
        self._strip_cn = np.array(cn, dtype=float)
        self._strip_ca = np.array(ca, dtype=float)
        self._strip_sum = np.zeros((nl, self._strip_owner.size))
        self._strip_sum[self._strip_owner, np.arange(self._strip_owner.size)] = 1.0

    # ------------------------------------------------------------------ sizes
    @property
    def nq(self) -> int:
        """Configuration size."""
        return self.robot.nq

    @property
    def nv(self) -> int:
        """Velocity size."""
        return self.robot.nv

    @property
    def n_thrusters(self) -> int:
        """Number of thrusters p."""
        return len(self.thrusters)

    @property
    def floating_base(self) -> bool:
        """Whether the robot has a free-flyer base (the first 6 velocities)."""
        return self.robot.floating_base

    @property
    def thrust_limits(self) -> tuple[Array, Array]:
        """Lower and upper thrust limits (p,) [N]."""
        lo = np.array([t.min_thrust for t in self.thrusters])
        hi = np.array([t.max_thrust for t in self.thrusters])
        return lo, hi

    def link(self, name: str) -> LinkHydro:
        """The hydrodynamic parameters named ``name``."""
        for link in self.links:
            if link.name == name:
                return link
        raise UnknownNameError("hydrodynamic link", name, [lk.name for lk in self.links])

    # ------------------------------------------------------------------ variants
    def with_current(self, current: Current | None) -> UnderwaterModel:
        """The same model in another current (None: still water)."""
        return UnderwaterModel(
            self.robot, self.links, self.thrusters, current=current, name=self.name
        )

    def without_hydrodynamics(self) -> UnderwaterModel:
        """The rigid robot alone: no added mass, damping, buoyancy or current.

        The thrusters stay. A controller built on it ignores the fluid.
        """
        return UnderwaterModel(
            self.robot,
            [lk.scaled(0.0) for lk in self.links],
            self.thrusters,
            current=None,
            name=f"{self.name} (dry)",
        )

    def replace_links(self, links: Sequence[LinkHydro]) -> UnderwaterModel:
        """The same robot, thrusters and current with other hydrodynamic parameters."""
        return UnderwaterModel(
            self.robot, links, self.thrusters, current=self.current, name=self.name
        )

    # ------------------------------------------------------------------ kinematics pass
    def _kinematics(self, q: Array, v: Array) -> None:
        model, data = self._model, self._data
        pin.forwardKinematics(model, data, q, v, self._zero)
        pin.computeJointJacobians(model, data)
        pin.updateFramePlacements(model, data)

    def _frame_jacobian(self, fid: int) -> Array:
        return np.asarray(pin.getFrameJacobian(self._model, self._data, fid, pin.LOCAL))

    # ------------------------------------------------------------------ the terms
    def terms(
        self, q: ArrayLike, v: ArrayLike, t: float = 0.0, thrust: ArrayLike | None = None
    ) -> DynamicsTerms:
        r"""All terms of the equations of motion at (q, v) and time t [s] (for the current).

        ``thrust`` (p,) [N], if given, is mapped to :math:`B(q) u` in the same pass.
        Vectorized over the links (one stacked Jacobian :math:`[J_1; \dots; J_L]`); equal to
        :meth:`terms_reference`.
        """
        qq = self.robot.check_configuration(q)
        vv = as_vector(v, "v", size=self.nv)
        u = None if thrust is None else as_vector(thrust, "thrust", size=self.n_thrusters)
        return self._terms(qq, vv, float(t), u)

    def _terms(self, qq: Array, vv: Array, t: float, thrust: Array | None) -> DynamicsTerms:
        """:meth:`terms` on validated inputs (the per-tick path of plants and controllers)."""
        self._kinematics(qq, vv)
        model, data = self._model, self._data
        nv, nl = self.nv, len(self.links)
        mass = np.zeros((nv, nv))
        restoring = np.zeros(nv)
        coriolis = np.zeros(nv)
        damping = np.zeros(nv)
        if nl:
            ids = self._link_ids
            jac = np.array([pin.getFrameJacobian(model, data, f, pin.LOCAL) for f in ids])
            drift = np.array(
                [pin.getFrameAcceleration(model, data, f, pin.LOCAL).vector for f in ids]
            )
            rot = np.array([data.oMf[f].rotation for f in ids])
            jflat = jac.reshape(6 * nl, nv)
            twist = (jflat @ vv).reshape(nl, 6)
            rel = twist.copy()
            if not self.current.is_zero:
                rot_t = rot.transpose(0, 2, 1)
                vc = rot_t @ self.current.velocity(t)
                rel[:, :3] -= vc
                drift[:, :3] += _cross_pairs(twist[:, 3:], vc) - rot_t @ self.current.acceleration(
                    t
                )
            if self._has_added_mass:
                ma = self._added_mass
                mass += jflat.T @ (ma @ jac).reshape(6 * nl, nv)
                mom = (ma @ rel[:, :, None])[:, :, 0]
                wa = (ma @ drift[:, :, None])[:, :, 0]
                # crf(V) h = [w x p; v x p + w x n]: the three cross products in one call
                w_, v_ = rel[:, 3:], rel[:, :3]
                cr = _cross_pairs(
                    np.concatenate([w_, v_, w_]),
                    np.concatenate([mom[:, :3], mom[:, :3], mom[:, 3:]]),
                )
                wa[:, :3] += cr[:nl]
                wa[:, 3:] += cr[nl : 2 * nl] + cr[2 * nl :]
                coriolis += jflat.T @ wa.reshape(-1)
            wd = (self._damping_lq @ np.concatenate([rel, np.abs(rel) * rel], axis=1)[:, :, None])[
                :, :, 0
            ]
            if self._strip_owner.size:
                wd -= self._strip_wrenches(rel)
            damping += jflat.T @ wd.reshape(-1)
            if self._has_buoyancy:
                # f_b = -R^T [0, 0, B] (NED): minus the buoyancy times the third row of R.
                fb = -self._buoyancy[:, None] * rot[:, 2, :]
                gb = np.concatenate([fb, _cross_pairs(self._center_b, fb)], axis=1)
                restoring -= jflat.T @ gb.reshape(-1)
        thrust_force = self._thrust_force(thrust)
        # The rigid-body passes overwrite data.v and data.a, so they come after the links.
        crba = np.array(pin.crba(model, data, qq))
        mass += np.triu(crba) + np.triu(crba, 1).T
        restoring += pin.computeGeneralizedGravity(model, data, qq)
        coriolis += pin.rnea(self._model_ng, self._data_ng, qq, vv, self._zero)
        return DynamicsTerms(mass, coriolis, damping, restoring, thrust_force)

    def _thrust_force(self, thrust: Array | None) -> Array:
        """B(q) u from the current kinematics pass (zeros without thrust)."""
        out = np.zeros(self.nv)
        if thrust is None or not self.thrusters:
            return out
        model, data = self._model, self._data
        for fid, js, wrenches in self._thruster_groups:
            jac = pin.getFrameJacobian(model, data, fid, pin.LOCAL)
            out += jac.T @ (wrenches @ thrust[js])
        return out

    def _strip_wrenches(self, rel: Array) -> Array:
        """Strip-theory drag wrenches (L, 6) acting on the links, all strips at once."""
        p = self._strip_points
        own = rel[self._strip_owner]
        vel = own[:, :3] + _cross_pairs(own[:, 3:], p)
        along = np.einsum("ij,ij->i", vel, self._strip_axis)
        v_a = along[:, None] * self._strip_axis
        v_n = vel - v_a
        speed_n = np.sqrt(np.einsum("ij,ij->i", v_n, v_n))
        f = (
            -(self._strip_cn * speed_n)[:, None] * v_n
            - (self._strip_ca * np.abs(along))[:, None] * v_a
        )
        w = np.concatenate([f, _cross_pairs(p, f)], axis=1)
        return self._strip_sum @ w

    def terms_reference(self, q: ArrayLike, v: ArrayLike, t: float = 0.0) -> DynamicsTerms:
        r"""The same as :meth:`terms`, written as a plain loop over the links (slow).

        Kept as the naive reference the vectorized :meth:`terms` is tested against.
        """
        qq = self.robot.check_configuration(q)
        vv = as_vector(v, "v", size=self.nv)
        self._kinematics(qq, vv)
        model, data = self._model, self._data
        nv = self.nv
        mass = np.zeros((nv, nv))
        restoring = np.zeros(nv)
        coriolis = np.zeros(nv)
        damping = np.zeros(nv)
        vc_world = self.current.velocity(t)
        ac_world = self.current.acceleration(t)
        has_current = bool(np.any(vc_world) or np.any(ac_world))
        gvec = np.array([0.0, 0.0, self.gravity_acceleration])
        for link, fid in zip(self.links, self._link_ids):
            jac = self._frame_jacobian(fid)
            rot = data.oMf[fid].rotation
            twist = jac @ vv
            drift = np.array(pin.getFrameAcceleration(model, data, fid, pin.LOCAL).vector)
            rel = twist.copy()
            if has_current:
                vc = rot.T @ vc_world
                rel[:3] -= vc
                drift[:3] += _cross(twist[3:], vc) - rot.T @ ac_world
            ma = link.added_mass
            if np.any(ma):
                mass += jac.T @ ma @ jac
                wa = ma @ drift + _crf_times(rel, ma @ rel)
                coriolis += jac.T @ wa
            wd = link.linear_damping @ rel + link.quadratic_damping @ (np.abs(rel) * rel)
            if link.strips is not None:
                wd = wd - link.strips.wrench(rel)
            damping += jac.T @ wd
            if link.buoyancy:
                # f_b = -R^T [0, 0, B]; g_b = -[f_b; r_b x f_b].
                fb = -link.buoyancy / self.gravity_acceleration * (rot.T @ gvec)
                restoring -= jac.T @ np.concatenate([fb, _cross(link.center_of_buoyancy, fb)])
        # The rigid-body passes overwrite data.v and data.a, so they come after the links.
        crba = np.array(pin.crba(model, data, qq))
        mass += np.triu(crba) + np.triu(crba, 1).T
        restoring += pin.computeGeneralizedGravity(model, data, qq)
        coriolis += pin.rnea(self._model_ng, self._data_ng, qq, vv, self._zero)
        return DynamicsTerms(mass, coriolis, damping, restoring, np.zeros(nv))

    def mass_matrix(self, q: ArrayLike) -> Array:
        """M(q) with added mass (nv, nv)."""
        return self.terms(q, self._zero).mass_matrix

    def bias(self, q: ArrayLike, v: ArrayLike, t: float = 0.0) -> Array:
        r""":math:`b = C\zeta + D\zeta + g` (nv,)."""
        return self.terms(q, v, t).bias

    def restoring(self, q: ArrayLike) -> Array:
        """g(q): weights and buoyancy (nv,)."""
        return self.terms(q, self._zero).restoring

    def forward_dynamics(
        self,
        q: ArrayLike,
        v: ArrayLike,
        tau: ArrayLike,
        t: float = 0.0,
        thrust: ArrayLike | None = None,
    ) -> Array:
        r""":math:`\dot\zeta = M(q)^{-1}(\tau + B(q) u - b(q, \zeta, t))` (nv,).

        Args:
            q: configuration (nq,).
            v: velocity :math:`\zeta` (nv,).
            tau: generalized force (nv,) [N, N m].
            t: time [s] (for the current).
            thrust: optional thrust u (p,) [N] of the model's thrusters.
        """
        terms = self.terms(q, v, t, thrust)
        rhs = as_vector(tau, "tau", size=self.nv) + terms.thrust - terms.bias
        return np.asarray(np.linalg.solve(terms.mass_matrix, rhs), dtype=float)

    def inverse_dynamics(self, q: ArrayLike, v: ArrayLike, a: ArrayLike, t: float = 0.0) -> Array:
        r""":math:`\tau = M(q)\dot\zeta + b(q, \zeta, t)` (nv,)."""
        terms = self.terms(q, v, t)
        return terms.mass_matrix @ as_vector(a, "a", size=self.nv) + terms.bias

    def coriolis_matrix(self, q: ArrayLike, v: ArrayLike) -> Array:
        r"""A Coriolis matrix :math:`C(q, \zeta)` (still water) with :math:`\dot M - 2C` skew.

        Rigid body: Pinocchio's ``computeCoriolisMatrix``. Added mass of link i:
        :math:`J_i^T M_{A,i} \dot J_i + J_i^T X(M_{A,i} V_i) J_i` with Fossen's skew
        parametrization :math:`X = [[0, -S(p)], [-S(p), -S(h)]]`, :math:`[p; h] = M_A V`,
        so that :math:`X V = \mathrm{crf}(V) M_A V` (Fossen 2011, Eq. 6.43).
        """
        qq = self.robot.check_configuration(q)
        vv = as_vector(v, "v", size=self.nv)
        model, data = self._model, self._data
        cmat = np.array(pin.computeCoriolisMatrix(model, data, qq, vv))
        self._kinematics(qq, vv)
        pin.computeJointJacobiansTimeVariation(model, data, qq, vv)
        for link, fid in zip(self.links, self._link_ids):
            jac = self._frame_jacobian(fid)
            djac = np.asarray(pin.getFrameJacobianTimeVariation(model, data, fid, pin.LOCAL))
            momentum = link.added_mass @ (jac @ vv)
            x = np.zeros((6, 6))
            sp = skew(momentum[:3])
            x[:3, 3:] = -sp
            x[3:, :3] = -sp
            x[3:, 3:] = -skew(momentum[3:])
            cmat += jac.T @ link.added_mass @ djac + jac.T @ x @ jac
        return cmat

    def thruster_matrix(self, q: ArrayLike) -> Array:
        r"""The thruster map :math:`B(q)` (nv, p): generalized force per newton of thrust."""
        qq = self.robot.check_configuration(q)
        model, data = self._model, self._data
        pin.computeJointJacobians(model, data, qq)
        out = np.zeros((self.nv, self.n_thrusters))
        for fid, js, wrenches in self._thruster_groups:
            # LOCAL frame Jacobians need the frame placement only, not all frames
            pin.updateFramePlacement(model, data, fid)
            out[:, js] = self._frame_jacobian(fid).T @ wrenches
        return out

    # ------------------------------------------------------------------ energy
    def kinetic_energy(self, q: ArrayLike, v: ArrayLike) -> float:
        r""":math:`T = \tfrac12 \zeta^T M(q) \zeta` [J], rigid body plus added mass."""
        vv = as_vector(v, "v", size=self.nv)
        return float(0.5 * vv @ self.mass_matrix(q) @ vv)

    def potential_energy(self, q: ArrayLike) -> float:
        r""":math:`U = -\sum_b m_b g z_{g,b} + \sum_i B_i z_{b,i}` [J] (NED: z down)."""
        qq = self.robot.check_configuration(q)
        model, data = self._model, self._data
        u = float(pin.computePotentialEnergy(model, data, qq))
        pin.updateFramePlacements(model, data)
        for link, fid in zip(self.links, self._link_ids):
            if link.buoyancy:
                z = float((data.oMf[fid].act(link.center_of_buoyancy))[2])
                u += link.buoyancy * z
        return u

    def energy(self, q: ArrayLike, v: ArrayLike) -> float:
        """Kinetic plus potential energy [J]."""
        return self.kinetic_energy(q, v) + self.potential_energy(q)

    def dissipation(self, q: ArrayLike, v: ArrayLike, t: float = 0.0) -> float:
        r"""Power of the damping forces on the fluid, :math:`\sum_i V_{r,i}^T w_{D,i} \ge 0` [W].

        In still water :math:`\dot E = \zeta^T \tau - \zeta^T D(q,\zeta)\zeta` and this equals
        :math:`\zeta^T D(q,\zeta)\zeta`.
        """
        vv = as_vector(v, "v", size=self.nv)
        return float(vv @ self.terms(q, vv, t).damping)

    def __repr__(self) -> str:
        return (
            f"UnderwaterModel({self.name!r}, nv={self.nv}, links={len(self.links)}, "
            f"thrusters={self.n_thrusters}, current={self.current!r})"
        )
