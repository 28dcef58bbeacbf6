r"""The whole-body torque controller: stack, contacts, activation ramps, reports per tick."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.control.wholebody.constrained import RETRY_MARK
from taskprio.control.wholebody.contacts import Contact, support_jacobian
from taskprio.control.wholebody.forces import (
    FRICTION_FACETS,
    MIN_NORMAL_FORCE,
    ForceConstraints,
    force_constraints,
    force_weights,
)
from taskprio.control.wholebody.polygon import support_margin
from taskprio.control.wholebody.report import ContactReport, contact_report, support_polygon
from taskprio.control.wholebody.resolve import WholeBodyResult, solve_levels
from taskprio.control.wholebody.support import (
    BASE_DOF,
    SupportFactorization,
    factorize_support,
    torque_map,
)
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.hierarchy import HQPWarmStart, Solution
from taskprio.inverses import InverseSpec, as_policies
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.stack import Stack

__all__ = ["CONTACT_DAMPING", "WholeBodyController"]

Array = NDArray[np.float64]

#: Relative excess over a torque limit that counts as a clipped joint: the torque level meets
#: its bounds to round-off (about 1e-12 relative), which is no saturation.
SATURATION_TOL = 1e-9

#: Default contact damping :math:`K_c` [1/s]: decays a measured contact velocity in ~ 20 ms.
CONTACT_DAMPING = 50.0


@dataclass
class _Ramp:
    start: float
    duration: float
    begin: float
    end: float

    def value(self, t: float) -> float:
        if t < self.start:
            return self.begin
        if self.duration <= 0.0 or t >= self.start + self.duration:
            return self.end
        s = (t - self.start) / self.duration
        smooth = s * s * (3.0 - 2.0 * s)  # C^1 smoothstep: zero rate at both ends
        return self.begin + (self.end - self.begin) * smooth


class _Schedule:
    """A task's activation over time: an initial value and ramps in time order."""

    def __init__(self, initial: float) -> None:
        self.initial = initial
        self.ramps: list[_Ramp] = []

    def value(self, t: float) -> float:
        out = self.initial
        for r in self.ramps:
            if t < r.start:
                break
            out = r.value(t)
        return out

    def add(self, start: float, duration: float, end: float) -> None:
        # A new switch overrides the ramps scheduled after it and starts from the value the
        # activation has at its start (so a ramp interrupted midway continues smoothly).
        begin = self.value(start)
        # A running ramp is cut there: value() uses the latest ramp that has started.
        self.ramps = [r for r in self.ramps if r.start < start]
        self.ramps.append(_Ramp(start, duration, begin, end))


class WholeBodyController:
    r"""Whole-body torque controller of a floating-base robot on its contacts.

    Every tick: :meth:`Robot.update` at the measured (q, v), the support Jacobian of
    ``contacts``, the stack's levels (tasks weighted by their activation), then
    :func:`resolve_wholebody`. Implements the :class:`~taskprio.sim.base.Controller` protocol
    with ``command_kind = "torque"``: the command is the (nv,) generalized force with zeros on
    the 6 base coordinates.

    Suggested stack (highest first): joint limits; balance (:class:`~taskprio.tasks.ComTask`,
    optionally a trunk orientation); operational tasks (hands, head); posture. The contacts are
    above all of them: they are built into :math:`N_s`.

    Args:
        robot: the controller's model (floating base); it is updated every tick.
        stack: the :class:`~taskprio.stack.Stack` of levels (the same object as for fixed-base
            robots; its ``inverse`` setting is not used, see ``inverse``).
        contacts: the contacts that hold (at least one for a standing robot).
        contact_damping: :math:`K_c` [1/s] in :math:`c_s = -\dot J_s v - K_c J_s v`.
        inverse: inverse policy, one or one per level; None (default): the stack's.
        distribute_forces: minimize the weighted contact forces in the internal-force null
            space (the docstring of :mod:`taskprio.control.wholebody`).
        torque_limits: (nv,) symmetric bounds [N m]; default the robot's (``inf`` where none);
            the command is clipped and the clipped joints counted in ``extras["saturated"]``.
        inactive: names of tasks that start switched off (activation 0).
        keep_forces_inside: add the contact level (:func:`force_constraints`): the contact
            forces are kept unilateral, inside the linearized friction cones and with the CoP
            inside the soles, a level of the hierarchy above the lowest ``relax_levels``
            levels (:mod:`~taskprio.control.wholebody.constrained`, solved by
            :func:`~taskprio.hierarchy.resolve_hqp`).
        relax_levels: levels the constraint levels may override, counted from the lowest
            (at least ``len(stack)``: the constraints on top of every task).
        min_normal_force: smallest normal force [N] the contact level keeps per contact.
        limit_torques: add the torque level :math:`|\Gamma_i| \le` ``torque_limits`` below
            the contact level (the command then needs no clipping where the level is
            feasible).
        friction_facets: faces of each linearized friction cone (>= 3).

    Extras recorded per tick: ``com`` (3,) [m]; ``contact_wrench`` (n_c, 6); ``normal_force``,
    ``unilateral_violation``, ``friction_violation`` [N], ``cop_violation`` [m] (n_c,)
    (:class:`ContactReport`); ``support_margin`` (1,) [m] signed distance of the CoM's ground
    projection to the support polygon (> 0 inside); ``contact_speed`` (1,) [m/s, rad/s]
    :math:`\|J_s v\|`; ``saturated`` (1,) number of clipped joints; ``force_slack`` (1,)
    the contact level's largest accepted violation (0 without it); ``torque_slack`` (1,) the
    torque level's largest accepted excess [N m]; ``torque_ratio`` (1,) the largest
    :math:`|\tau_i| / \tau_{max,i}` before clipping; ``constraint_retry`` (1,) 1 when the
    constrained hierarchy needed a retry this tick
    (:func:`~taskprio.control.wholebody.constrained.solve_constrained`); ``activation``
    (n_tasks,) in the order of ``stack.tasks``.
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        robot: Robot,
        stack: Stack,
        contacts: Sequence[Contact],
        *,
        contact_damping: float = CONTACT_DAMPING,
        inverse: InverseSpec | Sequence[InverseSpec] | None = None,
        distribute_forces: bool = True,
        torque_limits: ArrayLike | None = None,
        inactive: Sequence[str] = (),
        keep_forces_inside: bool = False,
        relax_levels: int = 1,
        min_normal_force: float = MIN_NORMAL_FORCE,
        limit_torques: bool = False,
        friction_facets: int = FRICTION_FACETS,
    ) -> None:
        if not robot.floating_base:
            raise TaskprioError(
                f"robot {robot.name!r} has a fixed base; the whole-body controller needs a "
                "free-flyer root (Robot.from_example_robot_data(name, floating_base=True))"
            )
        if len(stack) == 0:
            raise TaskprioError("the stack is empty: add at least one level")
        stack.check(robot)
        for c in contacts:
            robot.frame_id(c.frame)
        names = [c.name for c in contacts]
        if len(set(names)) != len(names):
            raise TaskprioError(f"contact names must be unique, got {names}")
        self.robot = robot
        self.stack = stack
        self.contacts = list(contacts)
        self.contact_damping = positive(contact_damping, "contact_damping", allow_zero=True)
        self.inverse = inverse
        self.distribute_forces = distribute_forces
        self.keep_forces_inside = keep_forces_inside
        if relax_levels < 0:
            raise TaskprioError(f"relax_levels must be >= 0, got {relax_levels}")
        self.relax_levels = int(relax_levels)
        self.min_normal_force = positive(min_normal_force, "min_normal_force", allow_zero=True)
        self.limit_torques = bool(limit_torques)
        if (
            isinstance(friction_facets, bool)
            or not isinstance(friction_facets, int)
            or friction_facets < 3
        ):
            raise TaskprioError(f"friction_facets must be an integer >= 3, got {friction_facets!r}")
        self.friction_facets = friction_facets
        # The constrained hierarchy's active sets, reused from one tick to the next.
        self._warm_start = HQPWarmStart()
        self._constraints: ForceConstraints | None = None
        self._support: Array = np.zeros((0, robot.nv))
        lim = (
            robot.torque_limits
            if torque_limits is None
            else as_vector(torque_limits, "torque_limits", size=robot.nv)
        )
        self.torque_limits = np.array(lim, dtype=float)
        self.torque_limits[:BASE_DOF] = np.inf
        self._force_weights = force_weights(self.contacts)
        task_names = [t.name for t in stack.tasks]
        self._ramps: dict[str, _Schedule] = {n: _Schedule(1.0) for n in task_names}
        for name in inactive:
            if name not in self._ramps:
                raise UnknownNameError("task", name, task_names)
            self._ramps[name] = _Schedule(0.0)
        self.last_result: WholeBodyResult | None = None
        self.last_report: ContactReport | None = None
        self._factorization: SupportFactorization | None = None
        self._torques: tuple[Array, Array] = (np.zeros((0, 0)), np.zeros(0))
        #: Names of the stack's levels (refreshed every tick).
        self.level_names: list[str] = stack.level_names

    # ------------------------------------------------------------------ activation
    def activation(self, name: str, t: float) -> float:
        """Activation in [0, 1] of task ``name`` at time t [s]."""
        if name not in self._ramps:
            raise UnknownNameError("task", name, self._ramps)
        return self._ramps[name].value(t)

    def switch(self, name: str, on: bool, *, start: float, duration: float = 0.5) -> None:
        """Ramp task ``name`` on (to 1) or off (to 0) from time ``start`` over ``duration`` [s].

        The ramp is a smoothstep from the activation the task has at ``start``; switches can
        be scheduled ahead (on at 1 s, off at 7 s); a switch replaces those scheduled after
        its ``start``.
        """
        if name not in self._ramps:
            raise UnknownNameError("task", name, self._ramps)
        duration = positive(duration, "duration", allow_zero=True)
        self._ramps[name].add(float(start), duration, 1.0 if on else 0.0)

    # ------------------------------------------------------------------ solve
    def _solve(self, active: set[str]) -> tuple[WholeBodyResult, list[int], list[Array]]:
        """Solve the active tasks on the support, on this tick's factorization.

        Set-based joint limits are activated by the engine (Moe et al. 2016).
        """
        fac = self._factorization
        if fac is None:
            raise TaskprioError("the whole-body controller has no factorization: call solve(t)")
        weights = self._force_weights if self.distribute_forces else None
        problem = self.stack.build(self.robot, acceleration=True, include=active)
        policies = (
            problem.policies
            if self.inverse is None
            else tuple(as_policies(self.inverse, len(problem.sizes)))
        )
        sol = solve_levels(
            problem.J,
            problem.b,
            problem.sizes,
            policies,
            fac,
            self._constraints,
            self.relax_levels,
            weights,
            problem.modes,
            self.stack.backend,
            torque_limits=self.torque_limits[BASE_DOF:] if self.limit_torques else None,
            warm_start=self._warm_start,
        )
        self.stack.record_active(problem, sol.active)
        errors = Stack.errors(
            problem, Solution(sol.qddot, sol.levels, sol.active, np.zeros((0, 0)), "", False)
        )
        return sol.finish(fac, self._torques), list(range(len(problem.sizes))), list(errors)

    def solve(self, t: float) -> tuple[WholeBodyResult, list[int], list[Array]]:
        """Solve at the robot's current (updated) state for time t, activations blended.

        Returns:
            The blended :class:`WholeBodyResult` (its ``levels`` are those of the solve with
            every task of nonzero activation), the stack indices of its levels, and every
            stack level's errors.
        """
        robot = self.robot
        Js, drift = support_jacobian(robot, self.contacts)
        self._support = Js
        cs = -drift - self.contact_damping * (Js @ robot.v)
        self._constraints = (
            force_constraints(
                robot,
                self.contacts,
                min_normal_force=self.min_normal_force,
                facets=self.friction_facets,
            )
            if self.keep_forces_inside and self.contacts
            else None
        )
        # One decomposition per state, shared by every solve.
        fac = factorize_support(robot.mass_matrix, robot.nonlinear_effects, Js, cs)
        self._factorization = fac
        hqp = self._constraints is not None or self.limit_torques
        distribute = self.distribute_forces and not hqp
        self._torques = torque_map(fac, self._force_weights if distribute else None)
        alpha = {name: r.value(t) for name, r in self._ramps.items()}
        full = {n for n, a in alpha.items() if a > 0.0}
        partial = [n for n, a in alpha.items() if 0.0 < a < 1.0]
        res, index, errors = self._solve(full)
        if partial:
            base = {n for n, a in alpha.items() if a >= 1.0}
            r0, _, _ = self._solve(base)
            if len(partial) == 1:
                r_all = [res]
            else:
                r_all = [self._solve(base | {n})[0] for n in partial]
            w = [alpha[n] for n in partial]
            tau = r0.tau + sum((a * (r.tau - r0.tau) for a, r in zip(w, r_all)), np.zeros(robot.nv))
            qdd = r0.qddot + sum(
                (a * (r.qddot - r0.qddot) for a, r in zip(w, r_all)), np.zeros(robot.nv)
            )
            f = r0.contact_forces + sum(
                (a * (r.contact_forces - r0.contact_forces) for a, r in zip(w, r_all)),
                np.zeros_like(r0.contact_forces),
            )
            # The blend is a convex combination of the solves: forces inside every cone and
            # torques within their limits stay so (the constraints are convex in Gamma).
            slack = max([r0.force_slack] + [r.force_slack for r in r_all])
            torque_slack = max([r0.torque_slack] + [r.torque_slack for r in r_all])
            res = WholeBodyResult(
                tau,
                qdd,
                f,
                res.levels,
                res.support_rank,
                res.torque_rank,
                slack,
                res.backend,
                res.handed_over,
                torque_slack,
            )
        return res, index, errors

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """One tick: torques (nv,) with zeros on the base, diagnostics and extras."""
        robot = self.robot
        robot.update(q, v)
        self.level_names = self.stack.level_names
        self.stack.update_references(t)
        res, index, errors = self.solve(t)
        report = contact_report(robot, self.contacts, res.contact_forces)
        self.last_result, self.last_report = res, report
        tau = np.clip(res.tau, -self.torque_limits, self.torque_limits)
        saturated = int(
            np.count_nonzero(np.abs(res.tau) > self.torque_limits * (1.0 + SATURATION_TOL))
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.abs(res.tau[BASE_DOF:]) / self.torque_limits[BASE_DOF:]
        L = len(self.stack)
        level_error = np.full(L, np.nan)
        sigma = np.full(L, np.inf)
        damping = np.zeros(L)
        for k, e in enumerate(errors):
            if e.size:
                level_error[k] = float(np.linalg.norm(e))
        for k, d in zip(index, res.levels):
            sigma[k] = d.sigma_min
            damping[k] = d.damping
        com = np.array(robot.com)
        Js = self._support
        margin = (
            support_margin(com[:2], support_polygon(robot, self.contacts))
            if self.contacts
            else -math.inf
        )
        extras = {
            "com": com,
            "contact_wrench": report.wrench,
            "normal_force": report.normal_force,
            "unilateral_violation": report.unilateral_violation,
            "friction_violation": report.friction_violation,
            "cop_violation": report.cop_violation,
            "support_margin": np.array([margin]),
            "contact_speed": np.array([float(np.linalg.norm(Js @ robot.v))]),
            "saturated": np.array([float(saturated)]),
            "force_slack": np.array([res.force_slack]),
            "torque_slack": np.array([res.torque_slack]),
            "torque_ratio": np.array([float(np.max(ratio, initial=0.0))]),
            "constraint_retry": np.array([float(RETRY_MARK in res.backend)]),
            "activation": np.array([self._ramps[tk.name].value(t) for tk in self.stack.tasks]),
        }
        return ControlOutput(tau, level_error, sigma, damping, extras)
