"""The results of a sweep: ``results.parquet``, ``results.csv`` and a self-contained ``sweep.html``.

The table has one row per finished run: ``run``, the swept parameters, ``status``, ``reason``,
``wall_time_s`` [s], every scalar metric (:func:`taskprio.sweep.run.scalar_metrics`) and the
run's folder. The report plots each metric against each swept parameter (a heat map of the
mean over the draws when exactly two parameters are on the grid), lists the failed runs with
their reason and shows the whole table, sortable by any column (a click on its header). The
figures are embedded PNGs; the page loads nothing from elsewhere.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from taskprio.sweep.run import write_atomic
from taskprio.sweep.spec import SweepPlan

__all__ = ["LEADING", "TRAILING", "results_frame", "write_results"]

#: Columns before the parameters, and after them before the metrics.
LEADING = ("run",)
TRAILING = ("status", "reason", "wall_time_s")
#: Columns of the row kept out of the table (bookkeeping).
HIDDEN = ("index", "fingerprint")
#: At most this many metrics are plotted (the table has all of them).
MAX_PLOTTED_METRICS = 24


def results_frame(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> Any:
    """The rows as a :class:`pandas.DataFrame`: run, parameters, status, metrics, folder."""
    import pandas as pd

    metric_cols: list[str] = []
    for row in rows:
        for k in row:
            fixed = (*LEADING, *TRAILING, *HIDDEN, "folder", *keys)
            if k not in fixed and k not in metric_cols:
                metric_cols.append(k)
    columns = [*LEADING, *keys, *TRAILING, *metric_cols, "folder"]
    frame = pd.DataFrame([{c: row.get(c) for c in columns} for row in rows], columns=columns)
    for c in [*metric_cols, "wall_time_s"]:
        frame[c] = pd.to_numeric(frame[c], errors="coerce")
    return frame


def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _numeric(values: Any) -> np.ndarray | None:
    """The values as floats, or None if any is not a number."""
    try:
        out = np.asarray([float(v) for v in values], dtype=float)
    except (TypeError, ValueError):
        return None
    return out


def _plots(frame: Any, keys: Sequence[str], grid: Sequence[str], metrics: Sequence[str]) -> str:
    """One figure per metric: against each parameter, or a heat map over two grid axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = frame[frame["status"].isin(["ok", "diverged"])]
    parts = []
    for metric in metrics:
        y = ok[metric].to_numpy(dtype=float)
        if not np.isfinite(y).any():
            continue
        heat = len(grid) == 2 and len(keys) >= 2
        fig, axes = plt.subplots(
            1, 1 if heat else len(keys), figsize=(4.2 if heat else 3.2 * len(keys), 2.8)
        )
        axes = np.atleast_1d(axes)
        if heat:
            table = ok.pivot_table(index=grid[1], columns=grid[0], values=metric, aggfunc="mean")
            im = axes[0].imshow(table.to_numpy(dtype=float), origin="lower", aspect="auto")
            axes[0].set_xticks(range(table.shape[1]), [f"{v:.3g}" for v in table.columns])
            axes[0].set_yticks(range(table.shape[0]), [f"{v:.3g}" for v in table.index])
            axes[0].set_xlabel(grid[0])
            axes[0].set_ylabel(grid[1])
            fig.colorbar(im, ax=axes[0])
        else:
            for ax, key in zip(axes, keys):
                x = _numeric(ok[key])
                if x is None:
                    labels = [str(v) for v in ok[key]]
                    names = sorted(set(labels))
                    x = np.asarray([names.index(v) for v in labels], dtype=float)
                    ax.set_xticks(range(len(names)), names)
                ax.plot(x, y, "o", ms=4, alpha=0.7)
                ax.set_xlabel(key)
                ax.grid(alpha=0.3)
            axes[0].set_ylabel(metric)
        fig.suptitle(metric, fontsize=9)
        parts.append(
            f"<figure><img alt='{html.escape(metric)}' "
            f"src='data:image/png;base64,{_png(fig)}'></figure>"
        )
    return "\n".join(parts)


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "<td data-v=''>–</td>"
    if isinstance(v, float | int | np.floating | np.integer) and not isinstance(v, bool):
        f = float(v)
        text = f"{f:.4g}" if f == 0 or 1e-3 <= abs(f) < 1e4 else f"{f:.3e}"
        return f"<td data-v='{f!r}'>{text}</td>"
    s = html.escape(str(v))
    return f"<td data-v='{s}'>{s}</td>"


_SCRIPT = """
for (const table of document.querySelectorAll('table.sortable')) {
  table.querySelectorAll('th').forEach((th, col) => th.addEventListener('click', () => {
    const body = table.tBodies[0];
    const down = th.dataset.order !== 'up';
    th.dataset.order = down ? 'up' : 'down';
    const key = r => r.cells[col].dataset.v;
    const rows = Array.from(body.rows).sort((a, b) => {
      const x = key(a), y = key(b), nx = parseFloat(x), ny = parseFloat(y);
      const c = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : x.localeCompare(y);
      return down ? c : -c;
    });
    rows.forEach(r => body.appendChild(r));
  }));
}
"""

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; font-size: 12px; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; white-space: nowrap; }
th { background: #eee; cursor: pointer; position: sticky; top: 0; }
td:first-child, th:first-child { text-align: left; }
figure { display: inline-block; margin: 0.3em; }
.wide { overflow-x: auto; max-height: 70vh; }
.failed td { background: #fee; }
"""


def render_html(
    plan: SweepPlan, frame: Any, *, total: int, wall_time_s: float, metrics: Sequence[str]
) -> str:
    """The sweep's self-contained report page."""
    keys = plan.keys
    grid = [a.key for a in plan.axes]
    counts = frame["status"].value_counts().to_dict()
    summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    bad = frame[~frame["status"].isin(["ok"])]
    failures = "".join(
        f"<tr><td>{html.escape(str(r['run']))}</td>"
        + "".join(_cell(r[k]) for k in keys)
        + f"<td>{html.escape(str(r['status']))}</td>"
        f"<td style='text-align:left'>{html.escape(str(r['reason']))}</td></tr>"
        for _, r in bad.iterrows()
    )
    head = "".join(f"<th>{html.escape(c)}</th>" for c in frame.columns)
    body = "".join(
        f"<tr class='{'failed' if r['status'] != 'ok' else ''}'>"
        + "".join(_cell(r[c]) for c in frame.columns)
        + "</tr>"
        for _, r in frame.iterrows()
    )
    plotted = list(metrics)[:MAX_PLOTTED_METRICS]
    plots = _plots(frame, keys, grid, plotted) if len(frame) else ""
    fail_block = (
        "<p>None.</p>"
        if bad.empty
        else "<table><tr><th>run</th>"
        + "".join(f"<th>{html.escape(k)}</th>" for k in keys)
        + f"<th>status</th><th>reason</th></tr>{failures}</table>"
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>sweep {html.escape(plan.name)}</title>
<style>{_STYLE}</style></head><body>
<h1>Sweep {html.escape(plan.name)}</h1>
<p>{html.escape(str(plan.source.name))} · {len(frame)} of {total} runs finished
({summary or "none"}) · swept: {html.escape(", ".join(keys))} · {wall_time_s:.1f} s wall time</p>
<h2>Metrics against the parameters</h2>
{plots or "<p>No finished run to plot.</p>"}
<h2>Runs that did not finish normally</h2>
{fail_block}
<h2>All runs</h2>
<p>Click a column header to sort.</p>
<div class="wide"><table class="sortable"><thead><tr>{head}</tr></thead>
<tbody>{body}</tbody></table></div>
<script>{_SCRIPT}</script>
</body></html>
"""


def write_results(
    out_dir: Path,
    plan: SweepPlan,
    rows: Sequence[Mapping[str, Any]],
    *,
    total: int,
    wall_time_s: float,
) -> list[Path]:
    """Write ``results.parquet``, ``results.csv`` and ``sweep.html``; returns their paths."""
    frame = results_frame(rows, plan.keys)
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    fixed = {*LEADING, *TRAILING, "folder", *plan.keys}
    metrics = [c for c in frame.columns if c not in fixed]
    page = render_html(plan, frame, total=total, wall_time_s=wall_time_s, metrics=metrics)
    return [
        write_atomic(out_dir / "results.parquet", buf.getvalue()),
        write_atomic(out_dir / "results.csv", frame.to_csv(index=False).encode("utf-8")),
        write_atomic(out_dir / "sweep.html", page.encode("utf-8")),
    ]
