r"""Case-study scenario files: the papers' experiments as validated TOML with located errors.

A scenario file whose ``[scenario]`` table names a ``study`` runs that case study (the
functions of :mod:`taskprio.scenarios.kinematic_cases`, ``torque_cases``,
``wholebody_cases`` and :mod:`taskprio.underwater.scenarios`) with the settings of the file.
Every built-in case is shipped this way, so ``taskprio run FILE`` reproduces it exactly and a
copy of the file changes any of its settings without code; ``taskprio sweep`` varies them.

Each study declares its fields (:class:`Field`: the dotted path in the file, the type, the
default, the case function's keyword); anything else in the file is an error naming the
file, the line and the field, with the fields the study takes. The tables::

    [scenario]    name, description?, study
    [robot]       name, floating_base? (whole body: true)     fixed base and whole body
    [vehicle]     name, links? (snake)                        underwater
                  or Fossen's coefficients of the hull (vehicle_dive, and with the
                  built-in arm mounted vms_inspection, vms_inspection_kinematic:
                  mass, inertia | M_RB, r_g, M_A, D_linear, D_quadratic, weight?,
                  buoyancy, r_b, ellipsoid?; see :mod:`taskprio.scenarios.vehicle_files`)
    [[thrusters]] position, direction, min_thrust, max_thrust, name?
                                                              (a vehicle by coefficients)
    [controller]  level?, method?, inverse?, eps?, lambda_max?, damping?, beta?,
                  hydrodynamics?, velocity_gain?, keep_forces_inside?, relax_levels?
    [simulation]  duration?, dt?, plant?
    [reference]   overshoot?                                  (arm7_singularity)
    [push]        time?, duration?, force_per_kg?, direction?  (push_recovery)
    [contacts]    friction?                                   (whole body)
    [schedule]    switch_on?, switch_off?, ramp?              (reach: task activation)
    [reach]       forward?, gaze?                             (reach)
    [squat]       depth?, period?                             (squat)
    [current]     velocity?                                   (underwater, NED [m/s])
    [thrust]      min?, max?                                  (vms_thruster_limits [N])
    [mismatch]    added_mass?, damping?, buoyancy?, center_of_buoyancy?
                                                              (the true plant against the
                                                              controller's model)
    [sweep]       see :mod:`taskprio.sweep.spec`

Which fields a study takes is listed by :data:`STUDIES` (``docs/scenarios.md`` has the
table).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from taskprio.robot import Robot
from taskprio.scenarios.schema import ScenarioError
from taskprio.scenarios.study import CaseOutput, Field, Locate, Study, StudyRun
from taskprio.scenarios.vehicle_files import FOSSEN_KEYS, fossen_from_values, validate_fossen

if TYPE_CHECKING:
    from taskprio.underwater.scenarios import VehicleBuilder

__all__ = [
    "ARM_STUDIES",
    "FOSSEN_STUDIES",
    "STUDIES",
    "Field",
    "Study",
    "StudyRun",
    "validate_study",
]

#: The studies whose ``[vehicle]`` may be given by Fossen's coefficients: the hull alone
#: (the dive) or the hull carrying the built-in arm (:data:`ARM_STUDIES`).
FOSSEN_STUDIES = ("vehicle_dive", "vms_inspection", "vms_inspection_kinematic")
#: The vehicle-manipulator studies: a hull by its coefficients gets the arm of
#: :func:`taskprio.underwater.vehicles.mount_arm`.
ARM_STUDIES = ("vms_inspection", "vms_inspection_kinematic")


# ----------------------------------------------------------------------------- validation
def _check(f: Field, value: Any, error: Callable[[str, str], ScenarioError]) -> Any:
    """The value of field ``f`` checked against its type (``error(path, problem)``)."""
    number = not isinstance(value, bool) and isinstance(value, int | float)
    if f.type == "bool":
        if not isinstance(value, bool):
            raise error(f.path, f"must be true or false, got {value!r}")
        return value
    if f.type == "choice":
        if value not in f.choices:
            raise error(
                f.path, f"{value!r} is not allowed; allowed values are: {', '.join(f.choices)}"
            )
        return value
    if f.type in ("count", "index"):
        low = 1 if f.type == "count" else 0
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise error(f.path, f"must be an integer >= {low}, got {value!r}")
        return value
    if f.type == "vector3":
        if not isinstance(value, list) or len(value) != 3:
            raise error(f.path, f"must be an array of 3 numbers, got {value!r}")
        for x in value:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise error(f.path, f"must be an array of 3 finite numbers, got {value!r}")
        return tuple(float(x) for x in value)
    if not number or not math.isfinite(value):
        raise error(f.path, f"must be a finite number, got {value!r}")
    v = float(value)
    if f.type == "positive" and v <= 0:
        raise error(f.path, f"must be > 0, got {value!r}")
    if f.type == "fraction" and v <= -1:
        raise error(f.path, f"must be a fraction > -1 (-0.2 is 20 % less), got {value!r}")
    return v


def validate_study(doc: Mapping[str, Any], *, file: str, locate: Locate | None) -> StudyRun:
    """Check a study file against its study's fields.

    Args:
        doc: the parsed file; ``doc["scenario"]["study"]`` names the study.
        file: the file name shown in errors.
        locate: ``locate(field_path) -> line or None``.

    Raises:
        ScenarioError: an unknown study, table or field, a missing robot, or a bad value.
    """

    def error(path: str, problem: str) -> ScenarioError:
        return ScenarioError(path, problem, file=file, line=locate(path) if locate else None)

    name = doc["scenario"]["study"]
    if not isinstance(name, str) or name not in STUDIES:
        raise error("scenario.study", f"{name!r} is not a study; studies are: {', '.join(STUDIES)}")
    study = STUDIES[name]
    by_path = {f.path: f for f in study.fields}
    fixed = {"scenario": ("name", "description", "study"), study.robot_table: ()}
    fixed[study.robot_table] = (
        ("name", "floating_base") if study.kind == "whole-body" else ("name",)
    )
    vehicle_table = doc.get("vehicle")
    fossen = (
        name in FOSSEN_STUDIES
        and isinstance(vehicle_table, Mapping)
        and any(k in vehicle_table for k in FOSSEN_KEYS if k != "name")
    )
    if fossen:
        fixed["vehicle"] = FOSSEN_KEYS
        fixed["thrusters"] = ()
    tables = sorted({p.split(".")[0] for p in by_path} | set(fixed) | {"controller", "sweep"})
    for table, content in doc.items():
        if table not in tables:
            raise error(
                table, f"unknown table for study {name!r}; its tables are: {', '.join(tables)}"
            )
        if table == "sweep" or (fossen and table == "thrusters"):
            continue
        if not isinstance(content, Mapping):
            raise error(table, f"must be a table, got {type(content).__name__}")
        allowed = [
            *fixed.get(table, ()),
            *(p.split(".", 1)[1] for p in by_path if p.startswith(f"{table}.")),
        ]
        if table == "controller":
            allowed.insert(0, "level")
        for key in content:
            if key not in allowed:
                raise error(
                    f"{table}.{key}",
                    f"study {name!r} does not take this field; fields of [{table}] are: "
                    f"{', '.join(allowed) or 'none'}",
                )
    robot_tab = doc.get(study.robot_table)
    values: dict[str, Any] = {}
    if fossen and isinstance(vehicle_table, Mapping):
        values["vehicle.fossen"] = validate_fossen(vehicle_table, doc.get("thrusters"), error)
        robot_tab = {"name": values["vehicle.fossen"]["name"]}
    if not isinstance(robot_tab, Mapping) or "name" not in robot_tab:
        raise error(f"{study.robot_table}.name", "is required")
    robot = robot_tab["name"]
    if robot not in study.robots and not fossen:
        raise error(
            f"{study.robot_table}.name",
            f"{robot!r} is not allowed for study {name!r}; allowed: {', '.join(study.robots)}",
        )
    if study.kind == "whole-body" and robot_tab.get("floating_base", True) is not True:
        raise error("robot.floating_base", "a whole-body study needs a floating base (true)")
    level = doc.get("controller", {}).get("level", study.level)
    if level != study.level:
        raise error(
            "controller.level", f"study {name!r} runs at level {study.level!r}, got {level!r}"
        )
    for f in study.fields:
        table, key = f.path.split(".", 1)
        content = doc.get(table, {})
        if key in content:
            values[f.path] = _check(f, content[key], error)
        elif f.default is not None:
            values[f.path] = f.default
    if study.check is not None:
        study.check(values, error)
    return StudyRun(study, robot, values)


# ----------------------------------------------------------------------------- the studies
def _kwargs(values: Mapping[str, Any], mapping: Mapping[str, str]) -> dict[str, Any]:
    """Case keyword arguments from the field values given (``{field path: keyword}``)."""
    return {kw: values[p] for p, kw in mapping.items() if p in values}


def _inverse_params(values: Mapping[str, Any]) -> dict[str, float]:
    inverse = values["controller.inverse"]
    if inverse in ("variable_damping", "low_isotropic"):
        keys = (
            ("eps", "lambda_max", "beta") if inverse == "low_isotropic" else ("eps", "lambda_max")
        )
        return {k: values[f"controller.{k}"] for k in keys}
    return {"damping": values["controller.damping"]} if inverse == "dls" else {}


def _kinematic_fields(duration: float, dt: float) -> tuple[Field, ...]:
    from taskprio.scenarios import kinematic_cases as kc

    return (
        Field(
            "controller.method", "choice", "nakamura", ("nakamura", "chiaverini"), "priority method"
        ),
        Field("controller.inverse", "choice", "pinv", kc.INVERSES, "inverse of every level"),
        Field(
            "controller.eps",
            "positive",
            kc.EPS,
            help="singular region of the damped inverses [m | rad]",
        ),
        Field("controller.lambda_max", "positive", kc.LAMBDA_MAX, help="largest damping [m | rad]"),
        Field(
            "controller.damping",
            "positive",
            kc.DLS_DAMPING,
            help="constant damping of dls [m | rad]",
        ),
        Field(
            "controller.beta",
            "positive",
            kc.BETA,
            help="isotropic floor of low_isotropic [m | rad]",
        ),
        Field("simulation.duration", "positive", duration, help="simulated time [s]"),
        Field("simulation.dt", "positive", dt, help="control period [s]"),
    )


_KINEMATIC_OPTIONS = {
    "duration": "simulation.duration",
    "dt": "simulation.dt",
    "method": "controller.method",
    "inverse": "controller.inverse",
}


def _kinematic_meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "robot": robot,
        "method": values["controller.method"],
        "inverse": values["controller.inverse"],
        "inverse_params": _inverse_params(values),
        "plant": "kinematic",
    }


def _planar(case: str) -> Callable[[str, Mapping[str, Any], Any], CaseOutput]:
    def call(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
        from taskprio.scenarios import kinematic_cases as kc

        fn = kc.planar_singularity if case == "planar_singularity" else kc.planar_acceleration
        return fn(
            values["controller.method"],
            values["controller.inverse"],
            duration=values["simulation.duration"],
            dt=values["simulation.dt"],
            inverse_params=_inverse_params(values),
            progress=progress,
        )

    return call


def _arm7(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
    from taskprio.scenarios import kinematic_cases as kc

    return kc.arm7_singularity(
        robot,
        values["controller.inverse"],
        method=values["controller.method"],
        duration=values["simulation.duration"],
        dt=values["simulation.dt"],
        overshoot=values["reference.overshoot"],
        inverse_params=_inverse_params(values),
        progress=progress,
    )


def _load(robot: str, values: Mapping[str, Any]) -> Robot:
    from taskprio import models

    return models.load(robot)


def _figure_eight(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
    from taskprio import models
    from taskprio.scenarios import torque_cases as tc

    return tc.panda_figure_eight(
        values["simulation.duration"],
        plant=values["simulation.plant"],
        dt=values["simulation.dt"],
        robot=models.load(robot),
    )


def _nakamura(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
    from taskprio.scenarios import torque_cases as tc

    return tc.nakamura_torque(
        values["simulation.duration"], law=values["controller.method"], dt=values["simulation.dt"]
    )


def _nakamura_meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    law = values["controller.method"]
    pinv = law in ("nakamura", "dynamically_consistent")
    return {
        "robot": robot,
        "method": law,
        "inverse": "pinv" if pinv else "variable_damping",
        "plant": "rigid_body",
    }


def _file_vehicle(case: str, coefficients: Mapping[str, Any]) -> VehicleBuilder:
    """``vehicle(current)`` of a hull given by its coefficients (and the arm, for a VMS)."""
    from taskprio.underwater.vehicles import mount_arm

    if case in ARM_STUDIES:
        return lambda current: mount_arm(fossen_from_values(coefficients, current))
    return lambda current: fossen_from_values(coefficients, current)


def _underwater_model(case: str) -> Callable[[str, Mapping[str, Any]], Robot]:
    def model(robot: str, values: Mapping[str, Any]) -> Robot:
        from taskprio.underwater import vehicles
        from taskprio.underwater.current import Current

        if "vehicle.fossen" in values:
            return _file_vehicle(case, values["vehicle.fossen"])(Current()).robot
        if robot == "eelume_snake":
            return vehicles.eelume_snake(values["vehicle.links"]).robot
        built: Robot = getattr(vehicles, robot)().robot
        return built

    return model


_MISMATCH = ("mismatch.added_mass", "mismatch.damping", "mismatch.buoyancy")


def _underwater(case: str, keywords: Mapping[str, str]) -> Callable[..., CaseOutput]:
    def call(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
        from taskprio.underwater import scenarios as us
        from taskprio.underwater.mismatch import ModelError

        kwargs = _kwargs(values, keywords)
        if any(p in values for p in (*_MISMATCH, "mismatch.center_of_buoyancy")):
            kwargs["model_error"] = ModelError(
                **{p.split(".")[1]: values[p] for p in _MISMATCH if p in values},
                center_of_buoyancy=values.get("mismatch.center_of_buoyancy", (0.0, 0.0, 0.0)),
            )
        if "vehicle.fossen" in values:
            kwargs["vehicle"] = _file_vehicle(case, values["vehicle.fossen"])
        fn: Callable[..., CaseOutput] = getattr(us, case)
        return fn(duration=values["simulation.duration"], **kwargs)

    return call


def _underwater_fields(
    plants: tuple[str, ...], *, current: tuple[float, float, float] | None
) -> tuple[Field, ...]:
    out = [
        Field("simulation.duration", "positive", 30.0, help="simulated time [s]"),
        Field("simulation.plant", "choice", plants[0], plants, "the true plant"),
        Field(
            "controller.hydrodynamics", "bool", True, help="hydrodynamics in the controller's model"
        ),
        Field("mismatch.added_mass", "fraction", help="true added mass = (1 + this) x nominal"),
        Field("mismatch.damping", "fraction", help="true damping = (1 + this) x nominal"),
        Field("mismatch.buoyancy", "fraction", help="true buoyancy = (1 + this) x nominal"),
        Field("mismatch.center_of_buoyancy", "vector3", help="offset of the first link's CB [m]"),
    ]
    if current is not None:
        out.append(Field("current.velocity", "vector3", current, help="current, NED world [m/s]"))
    return tuple(out)


_UNDERWATER_KEYWORDS = {
    "controller.hydrodynamics": "controller_hydrodynamics",
    "current.velocity": "current",
    "simulation.plant": "plant",
    "controller.velocity_gain": "velocity_gain",
    "vehicle.links": "n_links",
}


def _underwater_meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    return {"plant": values["simulation.plant"]}


def _wholebody(case: str, keywords: Mapping[str, str]) -> Callable[..., CaseOutput]:
    def call(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
        from taskprio.scenarios import wholebody_cases as wc

        fn: Callable[..., CaseOutput] = getattr(wc, case)
        return fn(robot, values["simulation.duration"], **_kwargs(values, keywords))

    return call


def _humanoid(robot: str, values: Mapping[str, Any]) -> Robot:
    from taskprio.scenarios import wholebody_cases as wc

    return wc.humanoid(robot)[0]


def _wholebody_meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    return {"robot": robot, "plant": "mujoco"}


_WHOLEBODY_COMMON = (
    Field("simulation.duration", "positive", 10.0, help="simulated time [s]"),
    Field("contacts.friction", "positive", help="the controller's friction coefficient"),
    Field("controller.keep_forces_inside", "bool", help="contact forces kept inside the cones"),
)

_PUSH_KEYWORDS = {
    "push.time": "push_time",
    "push.duration": "push_duration",
    "push.force_per_kg": "push_per_kg",
    "push.direction": "direction",
    "contacts.friction": "friction",
    "controller.keep_forces_inside": "keep_forces_inside",
    "controller.relax_levels": "relax_levels",
}
_REACH_KEYWORDS = {
    "reach.forward": "reach_forward",
    "reach.gaze": "gaze",
    "schedule.switch_on": "switch_on",
    "schedule.switch_off": "switch_off",
    "schedule.ramp": "ramp",
    "contacts.friction": "friction",
    "controller.keep_forces_inside": "keep_forces_inside",
}
_SQUAT_KEYWORDS = {"squat.depth": "depth", "squat.period": "period"}


def _underwater_study(case: str, vehicle: str, level: str, fields: tuple[Field, ...]) -> Study:
    """An underwater study; ``--plant`` when it has more than one plant."""
    options = {"duration": "simulation.duration"}
    if any(f.path == "simulation.plant" and len(f.choices) > 1 for f in fields):
        options["plant"] = "simulation.plant"
    return Study(
        case,
        "underwater",
        level,
        (vehicle,),
        fields,
        options,
        _underwater(case, _UNDERWATER_KEYWORDS),
        _underwater_model(case),
        _underwater_meta,
    )


def _wholebody_study(case: str, fields: tuple[Field, ...], keywords: Mapping[str, str]) -> Study:
    """A whole-body study on Talos or G1 (``--duration`` only)."""
    return Study(
        case,
        "whole-body",
        "torque",
        ("talos", "g1"),
        fields,
        {"duration": "simulation.duration"},
        _wholebody(case, keywords),
        _humanoid,
        _wholebody_meta,
    )


def _studies() -> dict[str, Study]:
    from taskprio.scenarios import contact_studies, hqp_studies
    from taskprio.scenarios import torque_cases as tc

    arms = ("anthropomorphic7", "panda")
    plants_vms = ("underwater", "mujoco")
    return {
        s.name: s
        for s in (
            Study(
                "planar_singularity",
                "fixed-base",
                "velocity",
                ("planar3",),
                _kinematic_fields(20.0, 0.005),
                _KINEMATIC_OPTIONS,
                _planar("planar_singularity"),
                _load,
                _kinematic_meta,
            ),
            Study(
                "planar_acceleration",
                "fixed-base",
                "acceleration",
                ("planar3",),
                _kinematic_fields(20.0, 0.002),
                _KINEMATIC_OPTIONS,
                _planar("planar_acceleration"),
                _load,
                _kinematic_meta,
            ),
            Study(
                "arm7_singularity",
                "fixed-base",
                "velocity",
                arms,
                (
                    *_kinematic_fields(10.0, 0.005),
                    Field(
                        "reference.overshoot", "number", 0.05, help="target beyond the reach [m]"
                    ),
                ),
                _KINEMATIC_OPTIONS,
                _arm7,
                _load,
                _kinematic_meta,
            ),
            Study(
                "panda_figure_eight",
                "fixed-base",
                "torque",
                ("panda",),
                (
                    Field("simulation.duration", "positive", 8.0, help="simulated time [s]"),
                    Field("simulation.dt", "positive", 1e-3, help="control period [s]"),
                    Field(
                        "simulation.plant",
                        "choice",
                        "rigid_body",
                        ("rigid_body", "mujoco"),
                        "plant",
                    ),
                ),
                {
                    "duration": "simulation.duration",
                    "dt": "simulation.dt",
                    "plant": "simulation.plant",
                },
                _figure_eight,
                _load,
                lambda robot, values: {
                    "robot": robot,
                    "method": "osc",
                    "inverse": "dynamically_consistent",
                    "plant": values["simulation.plant"],
                },
            ),
            Study(
                "nakamura_torque",
                "fixed-base",
                "torque",
                ("planar3",),
                (
                    Field("controller.method", "choice", "nakamura", tc.LAWS, "the torque law"),
                    Field("simulation.duration", "positive", tc.NAKAMURA_DURATION, help="[s]"),
                    Field("simulation.dt", "positive", 2e-3, help="control period [s]"),
                ),
                {
                    "duration": "simulation.duration",
                    "dt": "simulation.dt",
                    "method": "controller.method",
                },
                _nakamura,
                _load,
                _nakamura_meta,
            ),
            _underwater_study(
                "vms_inspection",
                "bluerov2_manipulator",
                "torque",
                _underwater_fields(plants_vms, current=(0.0, 0.3, 0.0)),
            ),
            _underwater_study(
                "vms_inspection_kinematic",
                "bluerov2_manipulator",
                "velocity",
                (
                    *_underwater_fields((*plants_vms, "kinematic"), current=(0.0, 0.3, 0.0)),
                    Field("controller.velocity_gain", "positive", help="velocity loop gain [1/s]"),
                ),
            ),
            _underwater_study(
                "snake_head_hold",
                "eelume_snake",
                "torque",
                (
                    *_underwater_fields(("underwater",), current=None),
                    Field("vehicle.links", "count", 10, help="number of links"),
                ),
            ),
            _underwater_study(
                "vehicle_dive",
                "bluerov2_heavy",
                "torque",
                _underwater_fields(plants_vms, current=(0.0, 0.0, 0.0)),
            ),
            _wholebody_study(
                "push_recovery",
                (
                    *_WHOLEBODY_COMMON,
                    Field("push.time", "positive", help="start of the push [s]"),
                    Field("push.duration", "positive", help="length of the push [s]"),
                    Field("push.force_per_kg", "number", help="force per kg of robot mass [N/kg]"),
                    Field("push.direction", "vector3", help="world direction of the force"),
                    Field("controller.relax_levels", "index", help="levels relaxed under the push"),
                ),
                _PUSH_KEYWORDS,
            ),
            _wholebody_study(
                "reach",
                (
                    *_WHOLEBODY_COMMON,
                    Field("reach.forward", "positive", help="target ahead of the hand [m]"),
                    Field("reach.gaze", "bool", help="a gaze task on the target"),
                    Field("schedule.switch_on", "positive", help="hand task ramped on at [s]"),
                    Field("schedule.switch_off", "positive", help="and off at [s]"),
                    Field("schedule.ramp", "positive", help="ramp length [s]"),
                ),
                _REACH_KEYWORDS,
            ),
            _wholebody_study(
                "squat",
                (
                    Field("simulation.duration", "positive", 10.0, help="simulated time [s]"),
                    Field("squat.depth", "positive", help="CoM height drop [m]"),
                    Field("squat.period", "positive", help="squat period [s]"),
                ),
                _SQUAT_KEYWORDS,
            ),
            *hqp_studies.STUDIES,
            *contact_studies.STUDIES,
        )
    }


#: Every study a scenario file can name, by name.
STUDIES: dict[str, Study] = _studies()
