"""Simulation: controllers against kinematic, rigid-body and MuJoCo plants.

:func:`simulate` runs a :class:`~taskprio.sim.base.Controller` against a
:class:`~taskprio.sim.base.Plant` and returns a :class:`Trajectory`. The plants are in
:mod:`taskprio.sim.plants` (:class:`~taskprio.sim.plants.KinematicPlant`,
:class:`~taskprio.sim.plants.RigidBodyPlant`) and :mod:`taskprio.sim.mujoco_plant`
(``MujocoPlant``, imported lazily so that MuJoCo loads only when used).
"""

from taskprio.sim import plants
from taskprio.sim.base import CommandKind, Controller, ControlOutput, Plant
from taskprio.sim.plants import KinematicPlant, RigidBodyPlant, make_plant
from taskprio.sim.simulate import simulate
from taskprio.sim.trajectory import Trajectory

__all__ = [
    "CommandKind",
    "ControlOutput",
    "Controller",
    "KinematicPlant",
    "Plant",
    "RigidBodyPlant",
    "Trajectory",
    "make_plant",
    "plants",
    "simulate",
]
