"""Registration of the case studies in the scenario registry.

Each adapter maps :class:`~taskprio.scenarios.loader.RunOptions` onto a case function's
arguments and returns a :class:`~taskprio.scenarios.loader.RunResult` with the robot for the
report.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from taskprio.errors import SimulationDiverged
from taskprio.robot import Robot
from taskprio.scenarios.loader import RunOptions, RunResult, register_case
from taskprio.sim.trajectory import Trajectory

_done = False


def _guarded(
    fn: Callable[..., tuple[Trajectory, dict[str, Any]]], *args: Any, **kwargs: Any
) -> tuple[Trajectory, dict[str, Any]]:
    """Run a case; a divergence gives its partial trajectory (marked) instead of an error."""
    try:
        return fn(*args, **kwargs)
    except SimulationDiverged as e:
        traj = e.trajectory
        if not isinstance(traj, Trajectory) or len(traj) == 0:
            raise
        return traj, {"diverged_at": e.time, "diverged": e.reason}


def _result(
    out: tuple[Trajectory, dict[str, Any]], robot: Robot, settings: dict[str, Any], /, **meta: Any
) -> RunResult:
    traj, extra = out
    traj.meta.update({k: v for k, v in meta.items() if k not in traj.meta or k == "scenario"})
    traj.meta.setdefault("joint_names", robot.joint_names)
    return RunResult(traj, robot, dict(extra), settings)


def _kinematic() -> None:
    from taskprio import models
    from taskprio.scenarios import kinematic_cases as kc

    vd = {"eps": kc.EPS, "lambda_max": kc.LAMBDA_MAX}

    def params(inverse: str) -> dict[str, float]:
        if inverse in ("variable_damping", "low_isotropic"):
            return vd
        return {"damping": kc.DLS_DAMPING} if inverse == "dls" else {}

    def planar(
        name: str, fn: Callable[..., tuple[Trajectory, dict[str, Any]]], duration: float, dt: float
    ) -> Callable[[RunOptions], RunResult]:
        def run(o: RunOptions) -> RunResult:
            method, inverse = o.method or "nakamura", o.inverse or "pinv"
            d, h = o.duration or duration, o.dt or dt
            out = _guarded(fn, method, inverse, duration=d, dt=h, progress=o.progress)
            return _result(
                out,
                models.load("planar3"),
                {
                    "case": name,
                    "method": method,
                    "inverse": inverse,
                    "inverse_params": params(inverse),
                    "duration": d,
                    "dt": h,
                },
                scenario=name,
                robot="planar3",
                method=method,
                inverse=inverse,
                inverse_params=params(inverse),
                plant="kinematic",
            )

        return run

    register_case(
        "planar-singularity",
        "Planar 3-R arm: tip position > tip orientation through an algorithmic singularity "
        "(Nakamura 1987, Chiaverini 1997)",
        "planar3",
        planar("planar-singularity", kc.planar_singularity, 20.0, 0.005),
        options=("duration", "dt", "method", "inverse"),
        choices={"method": ("nakamura", "chiaverini"), "inverse": kc.INVERSES},
    )
    register_case(
        "planar-acceleration",
        "The planar singularity case at acceleration level (kinematic plant)",
        "planar3",
        planar("planar-acceleration", kc.planar_acceleration, 20.0, 0.002),
        options=("duration", "dt", "method", "inverse"),
        choices={"method": ("nakamura", "chiaverini"), "inverse": kc.INVERSES},
    )

    def arm(robot_name: str) -> Callable[[RunOptions], RunResult]:
        name = "arm7-singularity" if robot_name == "anthropomorphic7" else "panda-singularity"

        def run(o: RunOptions) -> RunResult:
            method, inverse = o.method or "nakamura", o.inverse or "pinv"
            d, h = o.duration or 10.0, o.dt or 0.005
            out = _guarded(
                kc.arm7_singularity,
                robot_name,
                inverse,
                method=method,
                duration=d,
                dt=h,
                progress=o.progress,
            )
            return _result(
                out,
                models.load(robot_name),
                {
                    "case": name,
                    "robot": robot_name,
                    "method": method,
                    "inverse": inverse,
                    "inverse_params": params(inverse),
                    "duration": d,
                    "dt": h,
                },
                scenario=name,
                inverse_params=params(inverse),
                plant="kinematic",
            )

        return run

    for robot_name, label in (
        ("anthropomorphic7", "7-DoF anthropomorphic arm"),
        ("panda", "Franka Panda"),
    ):
        register_case(
            "arm7-singularity" if robot_name == "anthropomorphic7" else "panda-singularity",
            f"{label} stretched beyond its reach: joint limits > pose > elbow > posture",
            robot_name,
            arm(robot_name),
            options=("duration", "dt", "method", "inverse"),
            choices={"method": ("nakamura", "chiaverini"), "inverse": kc.INVERSES},
        )


def _torque() -> None:
    from taskprio import models
    from taskprio.scenarios import torque_cases as tc

    def figure_eight(o: RunOptions) -> RunResult:
        plant = o.plant or "rigid_body"
        d, h = o.duration or 8.0, o.dt or 1e-3
        robot = models.load("panda")
        out = _guarded(tc.panda_figure_eight, d, plant=plant, dt=h, robot=robot)
        return _result(
            out,
            robot,
            {"case": "panda-figure-eight", "plant": plant, "duration": d, "dt": h},
            scenario="panda-figure-eight",
            robot="panda",
            method="osc",
            inverse="dynamically_consistent",
            plant=plant,
        )

    register_case(
        "panda-figure-eight",
        "Franka Panda tracks a figure-eight with operational-space control, posture in the "
        "null space (torque level)",
        "panda",
        figure_eight,
        options=("duration", "dt", "plant"),
        choices={"plant": ("rigid_body", "mujoco")},
    )

    def nakamura(o: RunOptions) -> RunResult:
        law = o.method or "nakamura"
        d, h = o.duration or tc.NAKAMURA_DURATION, o.dt or 2e-3
        out = _guarded(tc.nakamura_torque, d, law=law, dt=h)
        return _result(
            out,
            models.load("planar3"),
            {"case": "nakamura-torque", "law": law, "duration": d, "dt": h},
            scenario="nakamura-torque",
            robot="planar3",
            method=law,
            inverse="pinv" if law in ("nakamura", "dynamically_consistent") else "variable_damping",
            plant="rigid_body",
        )

    register_case(
        "nakamura-torque",
        "Nakamura (1987) planar case at torque level; --method picks the torque law",
        "planar3",
        nakamura,
        options=("duration", "dt", "method"),
        choices={"method": tc.LAWS},
    )


def _underwater() -> None:
    import inspect

    from taskprio.underwater import scenarios as us
    from taskprio.underwater import vehicles
    from taskprio.underwater.mismatch import DEFAULT_MODEL_ERROR

    # The replay needs the case's own snake: its number of links is the case's default.
    snake_links = inspect.signature(us.snake_head_hold).parameters["n_links"].default

    def vms() -> Robot:
        return vehicles.bluerov2_manipulator().robot

    def rov() -> Robot:
        return vehicles.bluerov2_heavy().robot

    def case(
        name: str,
        fn: Callable[..., tuple[Trajectory, dict[str, Any]]],
        robot: Callable[[], Robot],
        plants: tuple[str, ...] = (),
        **kwargs: Any,
    ) -> Callable[[RunOptions], RunResult]:
        def run(o: RunOptions) -> RunResult:
            d = o.duration or 30.0
            plant = o.plant or "underwater"
            extra = {"plant": plant} if plants else {}
            out = _guarded(fn, duration=d, **extra, **kwargs)
            return _result(
                out, robot(), {"case": name, "duration": d, **extra}, scenario=name, plant=plant
            )

        return run

    entries: list[tuple[str, str, str, Callable[[RunOptions], RunResult], tuple[str, ...]]] = [
        (
            "underwater-vms",
            "BlueROV2 with a 4-DoF arm holds its end effector in a 0.3 m/s cross current",
            "bluerov2_manipulator",
            case("underwater-vms", us.vms_inspection, vms, ("underwater", "mujoco")),
            ("underwater", "mujoco"),
        ),
        (
            "underwater-vms-kinematic",
            "the same at kinematic level: CLIK (joint limits > EE pose > roll/pitch > heading + "
            "posture) tracked by a velocity loop",
            "bluerov2_manipulator",
            case(
                "underwater-vms-kinematic",
                us.vms_inspection_kinematic,
                vms,
                ("underwater", "mujoco", "kinematic"),
            ),
            ("underwater", "mujoco", "kinematic"),
        ),
        (
            "underwater-vms-mismatch",
            "VMS hold against a true plant with +20 % added mass, -20 % damping, CB 5 cm higher",
            "bluerov2_manipulator",
            case(
                "underwater-vms-mismatch", us.vms_inspection, vms, model_error=DEFAULT_MODEL_ERROR
            ),
            (),
        ),
        (
            "underwater-vms-dry",
            "VMS hold with the hydrodynamics removed from the controller's model",
            "bluerov2_manipulator",
            case("underwater-vms-dry", us.vms_inspection, vms, controller_hydrodynamics=False),
            (),
        ),
        (
            "underwater-snake",
            "Eelume-like snake holds its head pose while its tail swings",
            "eelume_snake",
            case(
                "underwater-snake",
                us.snake_head_hold,
                lambda: vehicles.eelume_snake(snake_links).robot,
            ),
            (),
        ),
        (
            "underwater-dive",
            "BlueROV2 Heavy dives to 5 m and turns to 90 deg heading",
            "bluerov2_heavy",
            case("underwater-dive", us.vehicle_dive, rov, ("underwater", "mujoco")),
            ("underwater", "mujoco"),
        ),
        (
            "underwater-dive-current",
            "BlueROV2 Heavy dive to 5 m / 90 deg heading in a (0.2, 0.2, 0) m/s current",
            "bluerov2_heavy",
            case(
                "underwater-dive-current",
                us.vehicle_dive,
                rov,
                ("underwater", "mujoco"),
                current=(0.2, 0.2, 0.0),
            ),
            ("underwater", "mujoco"),
        ),
    ]
    for name, text, robot_name, run, plants in entries:
        register_case(
            name,
            text,
            robot_name,
            run,
            options=("duration", "plant") if plants else ("duration",),
            choices={"plant": plants} if plants else None,
        )


def _wholebody() -> None:
    from taskprio.scenarios import wholebody_cases as wc

    def case(
        name: str, fn: Callable[..., tuple[Trajectory, dict[str, Any]]], robot_name: str
    ) -> Callable[[RunOptions], RunResult]:
        def run(o: RunOptions) -> RunResult:
            d = o.duration or 10.0
            out = _guarded(fn, robot_name, d)
            robot = wc.humanoid(robot_name)[0]
            return _result(
                out,
                robot,
                {"case": name, "robot": robot_name, "duration": d},
                scenario=name,
                robot=robot_name,
                plant="mujoco",
            )

        return run

    descriptions: dict[str, tuple[str, Callable[..., tuple[Trajectory, dict[str, Any]]]]] = {
        "push": ("balance under a 0.1 s push on the pelvis", wc.push_recovery),
        "reach": ("hand reaches out of the support region, CoM over the feet", wc.reach),
        "squat": ("squat, centre-of-mass height tracking", wc.squat),
    }
    for robot_name, label in (("talos", "Talos"), ("g1", "Unitree G1")):
        for kind, (text, fn) in descriptions.items():
            name = f"{robot_name}-{kind}"
            register_case(
                name,
                f"{label}, whole-body torque control on MuJoCo contacts: {text}",
                robot_name,
                case(name, fn, robot_name),
                options=("duration",),
            )


def register_all() -> None:
    """Register every case study (once)."""
    global _done
    if _done:
        return
    for register in (_kinematic, _torque, _underwater, _wholebody):
        register()
    _done = True
