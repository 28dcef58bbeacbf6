"""Sphinx directives of the taskprio docs: content generated from the code at build time.

``.. taskprio-schema::``
    The scenario-file schema as a table, read from :func:`taskprio.scenarios.schema.validate`
    itself: each table is probed with an unknown key (the error lists the table's fields) and
    emptied of its fields (the errors name the required ones), so the page cannot drift from
    the validator.

``.. taskprio-case:: NAME``
    Runs a case study for a short time, draws its figure into ``_generated/NAME.png`` and
    inserts the figure and a table of the run's numbers (see :data:`CASES`).

API pages: when the builder starts, ``api/*.rst`` is written with one ``automodule`` per
public module of taskprio (found by walking the package), so a module that lands later is
documented without editing the docs.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from docutils import nodes
from docutils.parsers.rst import Directive
from matplotlib.figure import Figure
from sphinx.application import Sphinx

# ----------------------------------------------------------------------------- the schema
_BASE: dict[str, Any] = {
    "scenario": {"name": "probe"},
    "robot": {"name": "planar3"},
    "simulation": {"duration": 1.0},
    "levels": [{"tasks": [{"type": "posture"}]}],
}


def _problem(doc: dict[str, Any]) -> tuple[str, str] | None:
    from taskprio.scenarios.schema import ScenarioError, validate

    try:
        validate(doc)
    except ScenarioError as e:
        return e.field, e.problem
    return None


def _fields(doc: dict[str, Any], put: Callable[[dict[str, Any], str, Any], None]) -> list[str]:
    """The fields the validator lists for the table that ``put`` writes an unknown key into."""
    probe = copy.deepcopy(doc)
    put(probe, "no_such_field", 1)
    found = _problem(probe)
    if found is None or "are: " not in found[1]:
        return []
    return [f.strip() for f in found[1].split("are: ", 1)[1].split(",")]


def _required(doc: dict[str, Any], table: Callable[[dict[str, Any]], dict[str, Any]]) -> set[str]:
    """Fields the validator reports as required when ``table(doc)`` is emptied."""
    probe = copy.deepcopy(doc)
    t = table(probe)
    keep = {k: v for k, v in t.items() if k == "type"}
    t.clear()
    t.update(keep)
    required: set[str] = set()
    for _ in range(12):
        found = _problem(probe)
        if found is None or found[1] != "is required":
            break
        key = found[0].rsplit(".", 1)[-1]
        required.add(key)
        t[key] = copy.deepcopy(_dummy(key))
    return required


def _own_fields(
    doc: dict[str, Any], put: Callable[[dict[str, Any], str, Any], None], every: list[str]
) -> list[str]:
    """The fields of one ``type`` of a table whose fields depend on its type.

    The validator first accepts any field of any type (``every``), then lists the fields of
    the given type when one of the others is present: one of them is tried after the other.
    """
    for candidate in every:
        if candidate in ("type", "name"):
            continue
        probe = copy.deepcopy(doc)
        put(probe, candidate, 1.0)
        found = _problem(probe)
        if found is not None and found[1].startswith("unknown field"):
            return [f.strip() for f in found[1].split("are: ", 1)[1].split(",")]
    return every


def _dummy(key: str) -> Any:
    return {"name": "probe", "duration": 1.0, "tasks": [{"type": "posture"}]}.get(key, 1.0)


def _choices() -> dict[str, str]:
    from taskprio.scenarios import schema as s

    def one_of(values: tuple[str, ...]) -> str:
        return " | ".join(f"``{v}``" for v in values)

    return {
        "controller.level": one_of(s.LEVELS),
        "controller.method": one_of(s.METHODS),
        "controller.inverse": one_of(s.INVERSES),
        "controller.projector": one_of(s.PROJECTORS),
        "controller.eps": f"default {s.DEFAULT_EPS}",
        "controller.lambda_max": f"default {s.DEFAULT_LAMBDA_MAX}",
        "controller.damping": f"default {s.DEFAULT_DAMPING}",
        "controller.beta": f"default {s.DEFAULT_BETA}",
        "simulation.plant": one_of(s.PLANTS),
        "simulation.dt": f"default {s.DEFAULT_DT} s",
        "simulation.duration": f"at most {s.MAX_DURATION:g} s",
        "task.type": one_of(s.TASK_TYPES),
        "task.axes": one_of(s.AXES),
        "task.criterion": one_of(s.CRITERIA),
        "trajectory.type": one_of(s.TRAJECTORY_TYPES),
    }


def schema_rows() -> list[tuple[str, list[str], set[str], str]]:
    """(table, fields, required fields, note) for every table of a scenario file."""
    from taskprio.scenarios import schema as s

    def top(name: str) -> Callable[[dict[str, Any], str, Any], None]:
        return lambda d, k, v: d.setdefault(name, {}).__setitem__(k, v)

    def task_doc(kind: str) -> dict[str, Any]:
        d = copy.deepcopy(_BASE)
        d["levels"][0]["tasks"][0] = {"type": kind}
        return d

    def task_put(d: dict[str, Any], k: str, v: Any) -> None:
        d["levels"][0]["tasks"][0][k] = v

    rows = [("(the file)", _fields(_BASE, lambda d, k, v: d.__setitem__(k, v)), set(), "")]
    for name in ("scenario", "robot", "controller", "simulation"):
        req = _required(_BASE, lambda d, n=name: d.setdefault(n, {}))
        rows.append((f"[{name}]", _fields(_BASE, top(name)), req, ""))
    level_req = _required(_BASE, lambda d: d["levels"][0])
    rows.append(
        (
            "[[levels]]",
            _fields(_BASE, lambda d, k, v: d["levels"][0].__setitem__(k, v)),
            level_req,
            "",
        )
    )
    every = _fields(_BASE, task_put)
    for kind in s.TASK_TYPES:
        doc = task_doc(kind)
        own = _own_fields(doc, task_put, every)
        req = _required(doc, lambda d: d["levels"][0]["tasks"][0])
        rows.append((f'[[levels.tasks]] type = "{kind}"', own, req, ""))

    def traj_put(d: dict[str, Any], k: str, v: Any) -> None:
        d["levels"][0]["tasks"][0]["trajectory"][k] = v

    for kind in s.TRAJECTORY_TYPES:
        doc = task_doc("position")
        doc["levels"][0]["tasks"][0]["frame"] = "ee"
        doc["levels"][0]["tasks"][0]["trajectory"] = {"type": kind}
        own = _own_fields(doc, traj_put, _fields(doc, traj_put))
        req = _required(doc, lambda d: d["levels"][0]["tasks"][0]["trajectory"])
        rows.append((f'[levels.tasks.trajectory] type = "{kind}"', own, req, ""))
    return rows


def _table(header: list[str], body: list[list[nodes.Node | str]], widths: list[int]) -> nodes.table:
    table = nodes.table()
    group = nodes.tgroup(cols=len(header))
    table += group
    for w in widths:
        group += nodes.colspec(colwidth=w)
    head = nodes.thead()
    group += head
    row = nodes.row()
    for h in header:
        row += nodes.entry("", nodes.paragraph(text=h))
    head += row
    tbody = nodes.tbody()
    group += tbody
    for cells in body:
        row = nodes.row()
        for c in cells:
            entry = nodes.entry()
            entry += c if isinstance(c, nodes.Node) else nodes.paragraph(text=c)
            row += entry
        tbody += row
    return table


def _literal_list(items: list[str], strong: set[str]) -> nodes.paragraph:
    para = nodes.paragraph()
    for i, item in enumerate(items):
        if i:
            para += nodes.Text(", ")
        lit = nodes.literal(text=item)
        para += nodes.strong("", "", lit) if item in strong else lit
    return para


class SchemaDirective(Directive):
    """The scenario-file schema, probed from the validator."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        choices = _choices()
        body: list[list[nodes.Node | str]] = []
        for table, fields, required, _ in schema_rows():
            prefix = "task" if table.startswith("[[levels.tasks]]") else ""
            prefix = "trajectory" if table.startswith("[levels.tasks.trajectory]") else prefix
            prefix = prefix or table.strip("[]")
            notes = [
                f"{f}: {choices[f'{prefix}.{f}']}" for f in fields if f"{prefix}.{f}" in choices
            ]
            body.append(
                [
                    nodes.paragraph("", "", nodes.literal(text=table)),
                    _literal_list(fields, required),
                    "; ".join(notes).replace("``", ""),
                ]
            )
        return [
            _table(["table", "fields (required in bold)", "allowed values"], body, [30, 45, 45])
        ]


# ------------------------------------------------------------------------------ case figures
def _figure(rows: int = 1) -> tuple[Figure, list[Any]]:
    fig = Figure(figsize=(7.5, 2.6 * rows), dpi=100)
    axes = list(np.atleast_1d(fig.subplots(rows, 1, sharex=True)))
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.16 if rows == 1 else 0.1, top=0.93)
    return fig, axes


def _planar() -> tuple[Figure, list[tuple[str, str]]]:
    from taskprio.errors import SimulationDiverged
    from taskprio.scenarios.kinematic_cases import planar_singularity

    fig, (ax1, ax2) = _figure(2)
    rows = []
    for method, inverse in (
        ("nakamura", "pinv"),
        ("nakamura", "variable_damping"),
        ("chiaverini", "pinv"),
        ("chiaverini", "variable_damping"),
    ):
        try:
            traj, _ = planar_singularity(method, inverse, duration=10.0, dt=0.01)
        except SimulationDiverged as e:
            traj = e.trajectory
        label = f"{method} / {inverse}"
        speed = np.linalg.norm(traj.v, axis=1)
        ax1.semilogy(traj.t, np.maximum(speed, 1e-6), label=label)
        ax2.plot(traj.t, traj.level_error[:, 1], label=label)
        rows.append(
            (
                label,
                f"{speed.max():.3g}",
                f"{np.nanmin(traj.sigma_min[:, 1]):.2e}",
                f"{1e3 * np.nanmax(traj.level_error[:, 0]):.3g}",
                f"{np.nanmax(traj.level_error[:, 1]):.3g}",
            )
        )
    ax1.set_ylabel("|qdot| [rad/s]")
    ax1.legend(fontsize=7)
    ax2.set_ylabel("e_2 (orientation) [rad]")
    ax2.set_xlabel("time [s]")
    header = (
        "method / inverse",
        "peak |qdot| [rad/s]",
        "min sigma_2",
        "max e_1 [mm]",
        "max e_2 [rad]",
    )
    return fig, [header, *rows]


def _osc() -> tuple[Figure, list[tuple[str, ...]]]:
    from taskprio.scenarios.torque_cases import panda_figure_eight

    traj, m = panda_figure_eight(duration=1.5)
    err = np.linalg.norm(traj.extras["frame_position"] - traj.extras["frame_target"], axis=1)
    fig, (ax,) = _figure(1)
    ax.semilogy(traj.t, np.maximum(err, 1e-9) * 1e3)
    ax.set_ylabel("tool position error [mm]")
    ax.set_xlabel("time [s]")
    rows = [("quantity", "value")]
    rows += [(k, f"{v:.4g}") for k, v in m.items() if isinstance(v, float) and math.isfinite(v)]
    return fig, rows


def _wholebody() -> tuple[Figure, list[tuple[str, ...]]]:
    from taskprio.scenarios.wholebody_cases import push_recovery

    traj, m = push_recovery("g1", 1.2, push_time=0.4)
    fig, (ax,) = _figure(1)
    com = traj.level_error[:, 1] * 1e3
    ax.plot(traj.t, com)
    ax.axvspan(0.4, 0.5, color="#d62728", alpha=0.15, lw=0, label="push")
    ax.set_ylabel("balance level error [mm | mrad]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=8)
    keys = (
        "com_error_max",
        "foot_slip_max",
        "peak_torque",
        "peak_torque_ratio",
        "base_torque_max",
        "unilateral_violation_max",
        "support_margin_min",
        "recovery_time",
    )
    rows = [("quantity", "value")]
    rows += [(k, f"{float(m[k]):.4g}") for k in keys if k in m]
    return fig, rows


def _underwater() -> tuple[Figure, list[tuple[str, ...]]]:
    from taskprio.underwater.scenarios import vms_inspection

    fig, (ax,) = _figure(1)
    rows = [("controller model", "tool error [mm]", "tool orientation error [rad]")]
    for hydro in (True, False):
        traj, m = vms_inspection(duration=3.0, controller_hydrodynamics=hydro)
        label = "with hydrodynamics" if hydro else "rigid body only"
        ax.plot(traj.t, traj.level_error[:, 1] * 1e3, label=label)
        rows.append(
            (label, f"{1e3 * m['ee_position_error_m']:.3g}", f"{m['ee_orientation_error_rad']:.3g}")
        )
    ax.set_ylabel("end-effector pose error [mm | mrad]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=8)
    return fig, rows


#: Case figures by directive argument: (function, caption).
CASES: dict[str, tuple[Callable[[], tuple[Figure, list[tuple[str, ...]]]], str]] = {
    "planar-singularity": (
        _planar,
        "Planar 3-R arm through the algorithmic singularity (path time-scaled to 10 s, "
        "dt = 10 ms): joint speed (top) and the level-2 orientation error (bottom).",
    ),
    "panda-figure-eight": (
        _osc,
        "Franka Panda, operational-space control of the TCP on a figure-eight (1.5 s, 1 kHz, "
        "rigid-body plant): tool position error.",
    ),
    "g1-push": (
        _wholebody,
        "Unitree G1 on MuJoCo contacts, a 1.5 N/kg push on the pelvis for 0.1 s at 0.4 s "
        "(1.2 s run): error of the balance level (CoM and pelvis orientation).",
    ),
    "vms-current": (
        _underwater,
        "BlueROV2 with a 4-DoF arm in a 0.3 m/s cross current (3 s): end-effector pose "
        "error with and without the hydrodynamics in the controller's model.",
    ),
}
_RESULTS: dict[str, tuple[Path, list[tuple[str, ...]]]] = {}


class CaseDirective(Directive):
    """A case study run for a short time at build time: its figure and its numbers."""

    required_arguments = 1
    has_content = False

    def run(self) -> list[nodes.Node]:
        env = self.state.document.settings.env
        name = self.arguments[0]
        if name not in CASES:
            raise self.error(f"unknown case {name!r}; cases are: {', '.join(CASES)}")
        make, caption = CASES[name]
        if name not in _RESULTS:
            fig, rows = make()
            out = Path(env.srcdir) / "_generated" / f"{name}.png"
            out.parent.mkdir(exist_ok=True)
            fig.savefig(out)
            _RESULTS[name] = (out, rows)
        out, rows = _RESULTS[name]
        rel = Path("/") / out.relative_to(env.srcdir)
        figure = nodes.figure()
        figure += nodes.image(uri=str(rel).replace("\\", "/"), alt=name)
        figure += nodes.caption(text=caption)
        header, *body = rows
        table = _table(list(header), [list(r) for r in body], [30] + [20] * (len(header) - 1))
        return [figure, table]


# -------------------------------------------------------------------------------- API pages
def public_modules() -> list[str]:
    """Every importable module of taskprio whose dotted name has no ``_``-prefixed part."""
    import pkgutil

    import taskprio

    names = ["taskprio"]
    for info in pkgutil.walk_packages(taskprio.__path__, "taskprio."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return sorted(names)


def write_api_pages(app: Sphinx) -> None:
    """Write ``api/<group>.rst``: the package's top-level modules, then one page per
    subpackage, each module with ``automodule``."""
    groups: dict[str, list[str]] = {}
    for name in public_modules():
        parts = name.split(".")
        is_pkg = Path(app.srcdir).parent.joinpath(*parts, "__init__.py").is_file()
        key = ".".join(parts[:2]) if len(parts) > 2 or is_pkg else "taskprio"
        groups.setdefault(key, []).append(name)
    out = Path(app.srcdir) / "api"
    out.mkdir(exist_ok=True)
    for old in out.glob("*.rst"):
        if old.stem not in groups:
            old.unlink()
    for key, modules in groups.items():
        title = "taskprio (core modules)" if key == "taskprio" else key
        lines = [title, "=" * len(title), ""]
        for mod in modules:
            lines += [mod, "-" * len(mod), "", f".. automodule:: {mod}"]
            if Path(app.srcdir).parent.joinpath(*mod.split("."), "__init__.py").is_file():
                # A package re-exports its modules' names (its __all__): they are documented
                # in their modules, the package page shows its docstring.
                lines += ["   :no-members:"]
            lines += [""]
        text = "\n".join(lines)
        page = out / f"{key}.rst"
        if not page.is_file() or page.read_text() != text:
            page.write_text(text)


def setup(app: Sphinx) -> dict[str, Any]:
    """Register the directives and the API page writer."""
    app.add_directive("taskprio-schema", SchemaDirective)
    app.add_directive("taskprio-case", CaseDirective)
    app.connect("builder-inited", write_api_pages)
    return {"parallel_read_safe": False, "version": "1"}
