r"""Soak runs: hours of closed loop at 1 kHz, checking memory, strict-level errors and drift.

Not a test (it runs for about an hour per case); run it as a script::

    python benchmarks/soak.py                 # 60 simulated minutes per case
    python benchmarks/soak.py --minutes 1     # a quick check
    python benchmarks/soak.py --cases clik osc --minutes 10

Cases (each built by its case study, so the soak exercises exactly the shipped controller,
stack and plant; the case's own ``simulate``/``run`` call is intercepted and replaced by a
streaming loop that keeps no history, so memory may only grow through a leak):

- ``clik``: :func:`taskprio.scenarios.kinematic_cases.arm7_singularity` on the Panda
  (CLIK, joint limits > end-effector pose > elbow > posture, out to and beyond the reach of
  the stretched arm and back, variable damping), its 10 s reference repeated periodically;
- ``osc``: :func:`taskprio.scenarios.torque_cases.panda_figure_eight` (operational-space
  control of the hand on the rigid-body plant, figure-eight of period 4 s);
- ``underwater``: :func:`taskprio.underwater.scenarios.vms_inspection` (the BlueROV2
  vehicle-manipulator holding its end effector in a cross current, thruster allocation),
  when :mod:`taskprio.underwater` provides it.

Every case runs at ``--dt`` (1 ms). Checks, over the time after ``--warmup``:

- **RSS flat**: the resident set size (psutil, else ``resource``) sampled every ``--sample``
  simulated seconds varies by at most ``--rss-limit`` (5 MB);
- **strict-level errors bounded**: every command and every level error finite, and the top
  strict level's error stays below the case's bound (its maximum over the first window after
  warm-up times ``--error-growth``, plus ``--error-floor``);
- **no drift**: the per-window maxima of each level's error neither trend upwards (last
  window vs first window after warm-up, same ratio and floor) and, for the periodic CLIK
  reference, the configuration at the same phase of successive periods is reported
  (redundancy resolution need not be cyclic; that figure is informative).

Prints one short report per case and a summary; the exit status is 1 when a check fails.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Megabytes per byte.
MB = 1024.0 * 1024.0


class _Captured(Exception):
    """Raised by the intercepted simulate/run to hand back the case's closed loop."""

    def __init__(self, parts: dict[str, Any]) -> None:
        super().__init__("captured")
        self.parts = parts


def _rss_bytes() -> float:
    """Current resident set size [bytes]."""
    try:
        import psutil

        return float(psutil.Process().memory_info().rss)
    except ImportError:  # pragma: no cover - psutil is in the test extras
        import resource

        # ru_maxrss is the peak [KiB on Linux]: flat peak <=> no growth beyond warm-up.
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024.0


@dataclass
class Loop:
    """A closed loop taken from a case study."""

    name: str
    controller: Any
    plant: Any
    q0: np.ndarray
    v0: np.ndarray
    #: Reference period [s] (time fed to the controller is t mod period); None: not periodic.
    period: float | None
    #: Index of the strict top level whose error is checked (first level that is not a
    #: set-based joint-limit level).
    strict: int
    description: str


@dataclass
class Report:
    """What one soak run measured."""

    name: str
    description: str
    simulated_s: float
    wall_s: float
    ticks: int
    level_names: list[str]
    rss_mb: list[float] = field(default_factory=list)
    rss_after_warmup_mb: tuple[float, float] = (math.nan, math.nan)
    window_max: list[np.ndarray] = field(default_factory=list)
    phase_q: list[np.ndarray] = field(default_factory=list)
    window_s: float = math.nan
    finite: bool = True
    failures: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- the cases
def _capture_clik() -> Loop:
    from taskprio.scenarios import kinematic_cases as kc

    def fake(robot, controller, q0, v0=None, *, dt, duration, plant, **_):
        raise _Captured(
            {"controller": controller, "plant": plant, "q0": q0, "v0": v0, "duration": duration}
        )

    original = kc.simulate
    kc.simulate = fake  # type: ignore[assignment]
    try:
        kc.arm7_singularity("panda", "variable_damping")
    except _Captured as c:
        p = c.parts
    finally:
        kc.simulate = original
    nv = p["controller"].inner.robot.nv
    v0 = np.zeros(nv) if p["v0"] is None else np.asarray(p["v0"], float)
    return Loop(
        "clik",
        p["controller"],
        p["plant"],
        np.asarray(p["q0"], float),
        v0,
        float(p["duration"]),
        1,
        "Panda CLIK (arm7_singularity, variable damping), kinematic plant, reference period "
        f"{p['duration']:g} s",
    )


def _capture_osc() -> Loop:
    from taskprio.scenarios import torque_cases as tc

    def fake(robot, controller, q0, v0=None, *, dt, duration, plant, **_):
        raise _Captured({"controller": controller, "plant": plant, "q0": q0, "v0": v0})

    original = tc.simulate
    tc.simulate = fake  # type: ignore[assignment]
    try:
        tc.panda_figure_eight()
    except _Captured as c:
        p = c.parts
    finally:
        tc.simulate = original
    nv = p["controller"].robot.nv
    v0 = np.zeros(nv) if p["v0"] is None else np.asarray(p["v0"], float)
    return Loop(
        "osc",
        p["controller"],
        p["plant"],
        np.asarray(p["q0"], float),
        v0,
        float(tc.FIGURE_EIGHT_PERIOD),
        0,
        "Panda OSC figure-eight (panda_figure_eight), rigid-body plant, period "
        f"{tc.FIGURE_EIGHT_PERIOD:g} s",
    )


def _capture_underwater() -> Loop | None:
    try:
        from taskprio.underwater import scenarios as us
    except ImportError:
        return None
    if not hasattr(us, "vms_inspection"):
        return None

    def fake(controller, plant, q0, v0, **_):
        raise _Captured({"controller": controller, "plant": plant, "q0": q0, "v0": v0})

    original = us.run
    us.run = fake
    try:
        us.vms_inspection()
    except _Captured as c:
        p = c.parts
    finally:
        us.run = original
    return Loop(
        "underwater",
        p["controller"],
        p["plant"],
        np.asarray(p["q0"], float),
        np.asarray(p["v0"], float),
        None,
        0,
        "BlueROV2 vehicle-manipulator end-effector hold in a 0.3 m/s cross current "
        "(vms_inspection), thruster plant",
    )


CASES: dict[str, Callable[[], Loop | None]] = {
    "clik": _capture_clik,
    "osc": _capture_osc,
    "underwater": _capture_underwater,
}


# --------------------------------------------------------------------------- the loop
def soak(loop: Loop, *, minutes: float, dt: float, warmup: float, sample: float) -> Report:
    """Run ``loop`` for ``minutes`` of simulated time without recording history."""
    ticks = round(minutes * 60.0 / dt)
    names = list(loop.controller.level_names)
    report = Report(loop.name, loop.description, ticks * dt, 0.0, ticks, names)
    plant, ctrl = loop.plant, loop.controller
    plant.reset(loop.q0.copy(), loop.v0.copy())
    q, v = loop.q0.copy(), loop.v0.copy()
    every = max(1, round(sample / dt))
    # Error windows: one reference period (else 60 s, or a tenth of a shorter run).
    window_s = loop.period or min(60.0, minutes * 6.0)
    window = max(every, round(window_s / dt))
    report.window_s = window * dt
    wmax = np.zeros(len(names))
    warm_ticks = round(warmup / dt)
    gc.collect()
    start = time.perf_counter()
    for i in range(ticks + 1):
        t = i * dt
        # A periodic reference restarts every period (i counts ticks, so no round-off).
        t_ref = (i % window) * dt if loop.period else t
        out = ctrl(t_ref, q, v)
        cmd = np.asarray(out.command, dtype=float)
        err = np.asarray(out.level_error, dtype=float)
        if not (np.all(np.isfinite(cmd)) and np.all(np.isfinite(err))):
            report.finite = False
            report.failures.append(f"non-finite command or level error at t = {t:.3f} s")
            break
        wmax = np.maximum(wmax, err)
        if i % window == 0 and i > 0:
            report.window_max.append(wmax)
            wmax = np.zeros(len(names))
            if loop.period:
                report.phase_q.append(np.asarray(q, dtype=float).copy())
        if i % every == 0:
            report.rss_mb.append(_rss_bytes() / MB)
        if i == ticks:
            break
        q, v = plant.step(cmd, dt)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            report.finite = False
            report.failures.append(f"non-finite state at t = {t + dt:.3f} s")
            break
    report.wall_s = time.perf_counter() - start
    report.ticks = i
    warm_samples = warm_ticks // every
    after = report.rss_mb[warm_samples:]
    if after:
        report.rss_after_warmup_mb = (min(after), max(after))
    return report


def check(
    report: Report,
    *,
    rss_limit: float,
    growth: float,
    floor: float,
    warmup: float,
    dt: float,
    strict: int,
    period: float | None,
) -> None:
    """Fill ``report.failures`` from the measured figures."""
    lo, hi = report.rss_after_warmup_mb
    if math.isfinite(lo) and hi - lo > rss_limit:
        report.failures.append(f"RSS grew by {hi - lo:.2f} MB after warm-up (> {rss_limit} MB)")
    first = math.ceil(warmup / report.window_s)
    w = report.window_max[first:]
    if len(w) >= 2:
        ref, last = w[0], w[-1]
        top = np.array([x[strict] for x in w])
        if np.max(top) > growth * ref[strict] + floor:
            report.failures.append(
                f"strict level {report.level_names[strict]!r} error {np.max(top):.3e} exceeds "
                f"{growth:g} x its first window's {ref[strict]:.3e} + {floor:g}"
            )
        for k, name in enumerate(report.level_names):
            if last[k] > growth * ref[k] + floor:
                report.failures.append(
                    f"level {name!r} drifts: last window max {last[k]:.3e} vs first {ref[k]:.3e}"
                )


def print_report(report: Report, strict: int) -> None:
    """A short human-readable report."""
    print(f"== {report.name}: {report.description}")
    print(
        f"   simulated {report.simulated_s:.0f} s ({report.ticks} ticks at 1/dt) in "
        f"{report.wall_s:.0f} s wall ({1e6 * report.wall_s / max(report.ticks, 1):.0f} us/tick)"
    )
    lo, hi = report.rss_after_warmup_mb
    if report.rss_mb:
        print(
            f"   RSS start {report.rss_mb[0]:.1f} MB, after warm-up {lo:.1f}..{hi:.1f} MB "
            f"(spread {hi - lo:.2f} MB), end {report.rss_mb[-1]:.1f} MB"
        )
    if report.window_max:
        w = np.array(report.window_max)
        for k, name in enumerate(report.level_names):
            tag = " (strict)" if k == strict else ""
            print(
                f"   level {name}{tag}: window max first {w[0, k]:.3e}, "
                f"last {w[-1, k]:.3e}, overall {np.max(w[:, k]):.3e}"
            )
    if len(report.phase_q) >= 2:
        dq = [float(np.linalg.norm(x - report.phase_q[0])) for x in report.phase_q]
        print(
            f"   configuration at the same phase, drift from the first period: last "
            f"{dq[-1]:.3e} rad, max {max(dq):.3e} rad over {len(dq)} periods"
        )
    print("   " + ("OK" if not report.failures else "FAIL: " + "; ".join(report.failures)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="simulated minutes per case")
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--dt", type=float, default=1e-3, help="control period [s]")
    parser.add_argument(
        "--warmup", type=float, default=None, help="warm-up [s] (default: 10%% of the run, <= 60)"
    )
    parser.add_argument("--sample", type=float, default=1.0, help="RSS sampling period [s]")
    parser.add_argument("--rss-limit", type=float, default=5.0, help="allowed RSS spread [MB]")
    parser.add_argument(
        "--error-growth", type=float, default=1.5, help="allowed growth factor of level errors"
    )
    parser.add_argument(
        "--error-floor", type=float, default=1e-6, help="absolute error slack [task units]"
    )
    args = parser.parse_args(argv)
    warmup = args.warmup if args.warmup is not None else min(60.0, 6.0 * args.minutes)
    failed = False
    for name in args.cases:
        loop = CASES[name]()
        if loop is None:
            print(f"== {name}: not available (taskprio.underwater provides no case), skipped")
            continue
        report = soak(loop, minutes=args.minutes, dt=args.dt, warmup=warmup, sample=args.sample)
        check(
            report,
            rss_limit=args.rss_limit,
            growth=args.error_growth,
            floor=args.error_floor,
            warmup=warmup,
            dt=args.dt,
            strict=loop.strict,
            period=loop.period,
        )
        print_report(report, loop.strict)
        sys.stdout.flush()
        failed = failed or bool(report.failures)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
