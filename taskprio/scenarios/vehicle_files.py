r"""Underwater vehicles described in a scenario file by Fossen's coefficient matrices.

A ``[vehicle]`` table of an underwater study names a built-in vehicle (``name =
"bluerov2_heavy"``) or gives the arguments of
:func:`taskprio.underwater.vehicles.fossen_vehicle` (Fossen 2011, Eq. 10.1: body frame about
the body origin, FRD axes, NED world) for the hull. In the vehicle-manipulator studies
(``vms_inspection``, ``vms_inspection_kinematic``) the built-in 4-DoF arm is mounted on that
hull (:func:`taskprio.underwater.vehicles.mount_arm`); Pinocchio has one gravity for every
body, :math:`g = W / m`, so ``weight`` left out (:math:`m \cdot 9.81` N) keeps the arm's at
9.81 m/s^2 as in the built-in ``bluerov2_manipulator``::

    [vehicle]
    name = "my-rov"                      # a label (default "vehicle")
    mass = 11.5                          # [kg]   } or M_RB = 6 x 6 about the body origin
    inertia = [0.16, 0.16, 0.16]         # [kg m^2] about the CG: 3 (diagonal) or 3 x 3
    r_g = [0.0, 0.0, 0.02]               # centre of gravity, body frame [m]
    M_A = [5.5, 12.7, 14.57, 0.12, 0.12, 0.12]     # added mass: 6 (diagonal) or 6 x 6
    D_linear = [4.03, 6.22, 5.18, 0.07, 0.07, 0.07]
    D_quadratic = [18.18, 21.66, 36.99, 1.55, 1.55, 1.55]
    weight = 112.8                       # W [N] (default mass x 9.81)
    buoyancy = 114.8                     # B [N]
    r_b = [0.0, 0.0, 0.0]                # centre of buoyancy, body frame [m]
    ellipsoid = [0.23, 0.17, 0.13]       # hull semi-axes [m] (for the MuJoCo plant)

    [[thrusters]]                        # on the hull (frame "base"); one table each
    position = [0.156, 0.111, 0.085]     # r_j, body frame [m]
    direction = [0.707, -0.707, 0.0]     # e_j (normalised)
    min_thrust = -40.0                   # [N]
    max_thrust = 50.0

Matrices are the positive (Fossen sign) coefficients: :math:`M_A = -\mathrm{diag}(X_{\dot u},
\dots)`, :math:`D_L = -\mathrm{diag}(X_u, \dots)`. With ``mass`` and ``inertia``,
:math:`M_{RB}` = ``pin.Inertia(m, r_g, I_g).matrix()``. Every value is checked where it is
written (the error names the file, line and field), and the vehicle is built once while the
file is read, so an inconsistent one (an added mass that is not positive semidefinite, a
thruster with no direction) fails before anything runs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pinocchio as pin

from taskprio.errors import TaskprioError
from taskprio.scenarios.schema import ScenarioError
from taskprio.underwater.current import Current
from taskprio.underwater.model import UnderwaterModel

__all__ = ["FOSSEN_KEYS", "GRAVITY", "THRUSTER_KEYS", "fossen_from_values", "validate_fossen"]

#: Keys of a ``[vehicle]`` table given by its coefficients.
FOSSEN_KEYS = (
    "name",
    "mass",
    "inertia",
    "M_RB",
    "r_g",
    "M_A",
    "D_linear",
    "D_quadratic",
    "weight",
    "buoyancy",
    "r_b",
    "ellipsoid",
)
#: Keys of a ``[[thrusters]]`` table.
THRUSTER_KEYS = ("name", "position", "direction", "min_thrust", "max_thrust")
#: Gravity [m/s^2] for the default weight, mass x GRAVITY (as the built-in vehicles).
GRAVITY = 9.81

Error = Callable[[str, str], ScenarioError]


def _numbers(value: Any, path: str, error: Error) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error(path, f"must be numbers, got {value!r}") from None
    if isinstance(value, bool) or a.dtype != float or not np.all(np.isfinite(a)):
        raise error(path, f"must be finite numbers, got {value!r}")
    return a


def _vector3(value: Any, path: str, error: Error) -> list[float]:
    a = _numbers(value, path, error)
    if a.shape != (3,):
        raise error(path, f"must be an array of 3 numbers, got {value!r}")
    return a.tolist()


def _square(value: Any, path: str, error: Error, n: int) -> list[list[float]]:
    """An n x n matrix, or n numbers for a diagonal one."""
    a = _numbers(value, path, error)
    if a.shape == (n,):
        a = np.diag(a)
    if a.shape != (n, n):
        raise error(path, f"must be {n} numbers (the diagonal) or an {n} x {n} array")
    return a.tolist()


def _scalar(value: Any, path: str, error: Error, *, allow_zero: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise error(path, f"must be a finite number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        raise error(path, f"must be {'>=' if allow_zero else '>'} 0, got {value!r}")
    return float(value)


def _thruster(table: Any, path: str, error: Error) -> dict[str, Any]:
    if not isinstance(table, Mapping):
        raise error(path, "must be a [[thrusters]] table")
    for key in table:
        if key not in THRUSTER_KEYS:
            raise error(
                f"{path}.{key}",
                f"unknown field; fields of a thruster are: {', '.join(THRUSTER_KEYS)}",
            )
    for key in ("position", "direction", "min_thrust", "max_thrust"):
        if key not in table:
            raise error(f"{path}.{key}", "is required")
    out: dict[str, Any] = {
        "position": _vector3(table["position"], f"{path}.position", error),
        "direction": _vector3(table["direction"], f"{path}.direction", error),
    }
    if not np.linalg.norm(out["direction"]) > 0:
        raise error(f"{path}.direction", "must be a nonzero vector")
    for key in ("min_thrust", "max_thrust"):
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            raise error(f"{path}.{key}", f"must be a finite number [N], got {v!r}")
        out[key] = float(v)
    if out["min_thrust"] > out["max_thrust"]:
        raise error(f"{path}.max_thrust", "must be >= min_thrust")
    name = table.get("name", "")
    if not isinstance(name, str):
        raise error(f"{path}.name", f"must be a string, got {name!r}")
    out["name"] = name
    return out


def validate_fossen(vehicle: Mapping[str, Any], thrusters: Any, error: Error) -> dict[str, Any]:
    """Check a ``[vehicle]`` table of coefficients and its ``[[thrusters]]``.

    Args:
        vehicle: the ``[vehicle]`` table.
        thrusters: the ``[[thrusters]]`` array (None if absent).
        error: ``error(field path, problem) -> ScenarioError`` (located).

    Returns:
        The vehicle's coefficients as plain numbers (``M_RB``, ``M_A``, ``D_linear``,
        ``D_quadratic``, ``weight``, ``buoyancy``, ``r_g``, ``r_b``, ``ellipsoid``,
        ``thrusters``, ``name``), ready for :func:`fossen_from_values`.

    Raises:
        ScenarioError: an unknown or missing field, a bad value, or a vehicle
            :func:`~taskprio.underwater.vehicles.fossen_vehicle` refuses.
    """
    for key in vehicle:
        if key not in FOSSEN_KEYS:
            raise error(
                f"vehicle.{key}",
                "unknown field; a vehicle given by its coefficients takes: "
                + ", ".join(FOSSEN_KEYS),
            )
    given_mrb, given_mass = "M_RB" in vehicle, "mass" in vehicle or "inertia" in vehicle
    if given_mrb == given_mass:
        raise error(
            "vehicle.M_RB",
            "give the rigid-body inertia as M_RB (6 x 6) or as mass and inertia (about the CG)",
        )
    for key in ("r_g", "M_A", "D_linear", "D_quadratic", "buoyancy", "r_b"):
        if key not in vehicle:
            raise error(f"vehicle.{key}", "is required")
    r_g = _vector3(vehicle["r_g"], "vehicle.r_g", error)
    if given_mrb:
        mrb = _square(vehicle["M_RB"], "vehicle.M_RB", error, 6)
        if "weight" not in vehicle:
            raise error("vehicle.weight", "is required with M_RB (W [N])")
    else:
        for key in ("mass", "inertia"):
            if key not in vehicle:
                raise error(f"vehicle.{key}", "is required with mass and inertia")
        mass = _scalar(vehicle["mass"], "vehicle.mass", error, allow_zero=False)
        inertia = np.array(_square(vehicle["inertia"], "vehicle.inertia", error, 3))
        if not np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-12 * np.max(np.abs(inertia))):
            raise error("vehicle.inertia", "must be symmetric (about the CG, body axes)")
        eigenvalues = np.linalg.eigvalsh(inertia)
        if not np.min(eigenvalues) > 0.0:
            raise error(
                "vehicle.inertia",
                f"must be positive definite [kg m^2], got eigenvalues {eigenvalues.tolist()}",
            )
        mrb = pin.Inertia(mass, np.array(r_g), inertia).matrix().tolist()
    weight = (
        _scalar(vehicle["weight"], "vehicle.weight", error, allow_zero=False)
        if "weight" in vehicle
        else float(vehicle["mass"]) * GRAVITY
    )
    if not isinstance(thrusters, list | type(None)):
        raise error("thrusters", "must be an array of [[thrusters]] tables")
    name = vehicle.get("name", "vehicle")
    if not isinstance(name, str) or not name.strip():
        raise error("vehicle.name", f"must be a non-empty string, got {name!r}")
    values: dict[str, Any] = {
        "name": name,
        "M_RB": mrb,
        "M_A": _square(vehicle["M_A"], "vehicle.M_A", error, 6),
        "D_linear": _square(vehicle["D_linear"], "vehicle.D_linear", error, 6),
        "D_quadratic": _square(vehicle["D_quadratic"], "vehicle.D_quadratic", error, 6),
        "weight": weight,
        "buoyancy": _scalar(vehicle["buoyancy"], "vehicle.buoyancy", error, allow_zero=True),
        "r_g": r_g,
        "r_b": _vector3(vehicle["r_b"], "vehicle.r_b", error),
        "ellipsoid": (
            _vector3(vehicle["ellipsoid"], "vehicle.ellipsoid", error)
            if "ellipsoid" in vehicle
            else None
        ),
        "thrusters": [
            _thruster(t, f"thrusters[{i}]", error) for i, t in enumerate(thrusters or [])
        ],
    }
    try:
        fossen_from_values(values, None)
    except TaskprioError as e:
        raise error("vehicle", f"not a valid vehicle: {e}") from e
    return values


def fossen_from_values(values: Mapping[str, Any], current: Current | None) -> UnderwaterModel:
    """The vehicle of :func:`validate_fossen`'s values, in ``current`` (None: still water)."""
    from taskprio.underwater.parameters import Ellipsoid
    from taskprio.underwater.thrusters import Thruster
    from taskprio.underwater.vehicles import fossen_vehicle

    thrusters = [
        Thruster(
            "base",
            np.array(t["position"]),
            np.array(t["direction"]),
            t["min_thrust"],
            t["max_thrust"],
            t["name"] or f"T{j + 1}",
        )
        for j, t in enumerate(values["thrusters"])
    ]
    axes = values["ellipsoid"]
    return fossen_vehicle(
        M_RB=np.array(values["M_RB"]),
        M_A=np.array(values["M_A"]),
        D_linear=np.array(values["D_linear"]),
        D_quadratic=np.array(values["D_quadratic"]),
        weight=values["weight"],
        buoyancy=values["buoyancy"],
        r_g=np.array(values["r_g"]),
        r_b=np.array(values["r_b"]),
        thrusters=thrusters,
        current=current,
        shape=None if axes is None else Ellipsoid(tuple(axes)),
        name=values["name"],
    )
