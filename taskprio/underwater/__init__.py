r"""Articulated underwater robots: per-link hydrodynamics, thrusters, current, plants, control.

The model is the per-link one of Schmidt-Didlauskies, Sorensen and Pettersen (2018) on
Fossen's marine-craft equations: added mass, damping and buoyancy of every link enter the
generalized equations of motion through the link Jacobians,
:math:`M(q)\dot\zeta + C(q,\zeta)\zeta + D(q,\zeta)\zeta + g(q) = [0; \tau_J] + B(q) u`.
World NED (z down), body axes FRD, twists [linear; angular], SI units.

Modules: :mod:`~taskprio.underwater.parameters` (per-link parameters, geometry helpers),
:mod:`~taskprio.underwater.model` (the equations of motion), :mod:`~taskprio.underwater.vehicles`
(REMUS 100, BlueROV2, the vehicle-manipulator, the snake), :mod:`~taskprio.underwater.plant`
(RK4 plant), :mod:`~taskprio.underwater.mujoco_plant` (MuJoCo fluid plant),
:mod:`~taskprio.underwater.allocation`, :mod:`~taskprio.underwater.tasks`,
:mod:`~taskprio.underwater.control` and :mod:`~taskprio.underwater.scenarios` (import those
three explicitly: they depend on :mod:`taskprio.tasks` and :mod:`taskprio.hierarchy`).
"""

from taskprio.underwater.allocation import AllocationResult, ThrustAllocator
from taskprio.underwater.current import Current
from taskprio.underwater.model import DynamicsTerms, UnderwaterModel, crf, skew
from taskprio.underwater.parameters import (
    Ellipsoid,
    LinkHydro,
    StripDrag,
    cylinder_inertia,
    cylinder_link,
    lamb_k_factors,
    spheroid_added_mass,
    spheroid_hull,
)
from taskprio.underwater.plant import UnderwaterPlant
from taskprio.underwater.thrusters import Thruster, thrusters_from_matrix
from taskprio.underwater.vehicles import (
    bluerov2_heavy,
    bluerov2_manipulator,
    eelume_snake,
    fossen_vehicle,
    remus100,
)

__all__ = [
    "AllocationResult",
    "Current",
    "DynamicsTerms",
    "Ellipsoid",
    "LinkHydro",
    "StripDrag",
    "ThrustAllocator",
    "Thruster",
    "UnderwaterModel",
    "UnderwaterPlant",
    "bluerov2_heavy",
    "bluerov2_manipulator",
    "crf",
    "cylinder_inertia",
    "cylinder_link",
    "eelume_snake",
    "fossen_vehicle",
    "lamb_k_factors",
    "remus100",
    "skew",
    "spheroid_added_mass",
    "spheroid_hull",
    "thrusters_from_matrix",
]
