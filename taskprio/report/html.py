"""One self-contained ``report.html``: summary, figures, settings and a 3-D replay.

Everything is inline (figures as base64 PNG; meshcat's viewer script and the replay commands
gzip-compressed and base64-encoded, inflated by the browser's ``DecompressionStream``), so the
file opens offline, can be mailed or attached, and never refers to other files.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from taskprio.report.replay import ReplayScene, compressed_viewer_js, scene_payload

#: Captions of the known figures, by file name.
CAPTIONS = {
    "fig_task_errors.png": "Norm of each priority level's task error (log scale).",
    "fig_joint_velocities.png": "Joint velocities and their Euclidean norm (dashed).",
    "fig_sigma_min.png": "Smallest singular value of each level's projected Jacobian "
    "J_k N_{k-1}; the shaded band is the singular region of variable "
    "damping.",
    "fig_damping.png": "Damping factor applied at each level.",
    "fig_torques.png": "Applied joint torques; dotted lines are the limits.",
    "fig_snapshots.png": "Stick figures of the arm over time (dark to bright) with the "
    "desired (dashed) and actual (red) tool paths.",
    "fig_tool_path.png": "Tool position per axis: desired (dashed) and actual.",
    "animation.gif": "The motion with time-synchronised task errors and joint speed.",
    "fig_pair_distances.png": "Distance of each collision pair; dashed: d_safe (shaded below). "
    "Below: the closest pair, ours beside pink's and mink's.",
    "fig_joint_limits.png": "Margin of each joint to its nearer position limit, against 0; "
    "below: the closest joint, ours beside the peers'.",
    "fig_contact_forces.png": "Friction ratio |f_t|/(mu f_n) per contact against the cone (1); "
    "normal forces against 0.",
    "fig_torque_ratio.png": "Largest commanded |tau_i|/tau_max,i (before clipping) against 1.",
}
#: Caption of the comparison figures (``fig_compare_*``).
COMPARISON_CAPTION = "The same quantity for every run of the group, on shared axes."


@dataclass
class RunSection:
    """One run shown in a report.

    Attributes:
        title: heading of the run.
        metrics: the run's metrics (the schema of :mod:`taskprio.report.metrics`).
        figures: PNG (or GIF) bytes by file name.
        settings: the scenario settings shown verbatim (a dict, rendered as JSON).
    """

    title: str
    metrics: Mapping[str, Any]
    figures: dict[str, bytes] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if x == 0.0:
            return "0"
        if abs(x) >= 1e4 or abs(x) < 1e-3:
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    return html.escape(str(x))


def _img(name: str, data: bytes) -> str:
    mime = "image/gif" if name.endswith(".gif") else "image/png"
    b64 = base64.b64encode(data).decode("ascii")
    default = COMPARISON_CAPTION if name.startswith("fig_compare_") else name
    cap = html.escape(CAPTIONS.get(name, default))
    return (
        f'<figure><img alt="{html.escape(name)}" src="data:{mime};base64,{b64}">'
        f"<figcaption>{cap}</figcaption></figure>"
    )


def level_table(metrics: Mapping[str, Any]) -> str:
    """The per-level summary table (HTML)."""
    rows = []
    for k, lv in enumerate(metrics.get("levels", [])):
        rows.append(
            f"<tr><td>{k + 1}</td><td>{html.escape(str(lv['name']))}</td>"
            f"<td>{_fmt(lv['rms_error'])}</td><td>{_fmt(lv['max_error'])}</td>"
            f"<td>{_fmt(lv['final_error'])}</td><td>{_fmt(lv['min_sigma'])}</td>"
            f"<td>{_fmt(lv['peak_damping'])}</td></tr>"
        )
    return (
        "<table class='levels'><thead><tr><th>#</th><th>level</th><th>RMS error</th>"
        "<th>max error</th><th>final error</th><th>min σ</th><th>peak λ</th></tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def _cards(m: Mapping[str, Any]) -> str:
    us = m.get("controller_us", {}) or {}
    items = [
        ("peak joint speed", _fmt(m.get("peak_joint_speed")), "rad/s (‖q̇‖₂)"),
        ("smallest σ", _fmt(m.get("min_sigma")), "over all levels"),
        ("peak damping λ", _fmt(m.get("peak_damping")), "over all levels"),
        ("controller tick", _fmt(us.get("median")), f"µs median, p99 {_fmt(us.get('p99'))}"),
    ]
    if m.get("peak_torque") is not None:
        ratio = m.get("peak_torque_ratio")
        sub = f"N m; {_fmt(100 * ratio, 3)} % of limit" if ratio is not None else "N m"
        items.append(("peak torque", _fmt(m.get("peak_torque")), sub))
    return (
        "<div class='cards'>"
        + "".join(
            f"<div class='card'><div class='k'>{k}</div><div class='v'>{v}</div>"
            f"<div class='s'>{s}</div></div>"
            for k, v, s in items
        )
        + "</div>"
    )


def comparison_table(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """A table with one row per run: peak speed, smallest σ, peak λ, final error per level."""
    n_levels = max((len(m.get("levels", [])) for _, m in rows), default=0)
    head = "".join(f"<th>final e<sub>{k + 1}</sub></th>" for k in range(n_levels))
    body = []
    for label, m in rows:
        lv = m.get("levels", [])
        finals = "".join(
            f"<td>{_fmt(lv[k]['final_error'] if k < len(lv) else None)}</td>"
            for k in range(n_levels)
        )
        body.append(
            f"<tr><td class='name'>{html.escape(label)}"
            + (
                f" <span class='bad'>stopped at {_fmt(m.get('simulated_time'))} s "
                f"({html.escape(str(m.get('stop_reason')))})</span>"
                if m.get("partial")
                else ""
            )
            + "</td>"
            f"<td>{_fmt(m.get('peak_joint_speed'))}</td><td>{_fmt(m.get('min_sigma'))}</td>"
            f"<td>{_fmt(m.get('peak_damping'))}</td>{finals}"
            f"<td>{_fmt((m.get('controller_us') or {}).get('median'))}</td></tr>"
        )
    return (
        "<table class='levels'><thead><tr><th>run</th><th>peak ‖q̇‖ [rad/s]</th>"
        f"<th>min σ</th><th>peak λ</th>{head}<th>tick [µs]</th></tr></thead>"
        f"<tbody>{''.join(body)}</tbody></table>"
    )


def _settings_block(settings: Mapping[str, Any]) -> str:
    text = json.dumps(settings, indent=2, default=str)
    return f"<pre class='settings'>{html.escape(text)}</pre>"


def _run_html(run: RunSection, *, open_: bool) -> str:
    m = run.metrics
    sub = (
        f"robot <b>{_fmt(m.get('robot'))}</b> · method <b>{_fmt(m.get('method'))}</b> · "
        f"inverse <b>{_fmt(m.get('inverse'))}</b> · plant <b>{_fmt(m.get('plant'))}</b> · "
        f"{_fmt(m.get('simulated_time'))} s at dt = {_fmt(m.get('dt'))} s "
        f"({_fmt(m.get('ticks'))} ticks)"
    )
    partial = ""
    if m.get("partial"):
        partial = (
            f"<div class='banner'>Partial run: {html.escape(str(m.get('stop_reason')))}"
            " – the results cover only the simulated time shown.</div>"
        )
    figs = "".join(_img(name, data) for name, data in run.figures.items())
    settings = _settings_block(run.settings) if run.settings else ""
    return (
        f"<details class='run' {'open' if open_ else ''}><summary>{html.escape(run.title)}"
        f"</summary><p class='sub'>{sub}</p>{partial}{_cards(m)}{level_table(m)}"
        f"<div class='figs'>{figs}</div>"
        + (f"<h3>Scenario settings</h3>{settings}" if settings else "")
        + "</details>"
    )


_CSS = """
:root { --fg:#1d2430; --muted:#5b6575; --line:#e3e7ee; --accent:#1f5fa8; --bg:#f7f8fa; }
* { box-sizing: border-box; }
body { margin:0; font:14px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;
       color:var(--fg); background:var(--bg); }
header { background:#fff; border-bottom:1px solid var(--line); padding:18px 32px; }
header h1 { margin:0; font-size:22px; }
header .sub, p.sub { color:var(--muted); margin:4px 0 0; }
main { max-width:1180px; margin:0 auto; padding:16px 32px 48px; }
section { background:#fff; border:1px solid var(--line); border-radius:8px;
          padding:16px 20px; overflow-x:auto;
          margin:16px 0; }
h2 { font-size:17px; margin:0 0 10px; } h3 { font-size:14px; margin:16px 0 6px; }
.banner { background:#fdecec; color:#8a1020; border:1px solid #f3b9bf; border-radius:6px;
          padding:8px 12px; margin:10px 0; font-weight:600; }
.cards { display:flex; flex-wrap:wrap; gap:10px; margin:12px 0; }
.card { flex:1 1 150px; border:1px solid var(--line); border-radius:8px; padding:8px 12px; }
.card .k { color:var(--muted); font-size:12px; text-transform:uppercase; letter-spacing:.04em; }
.card .v { font-size:20px; font-weight:600; font-variant-numeric:tabular-nums; }
.card .s { color:var(--muted); font-size:12px; }
table.levels { border-collapse:collapse; width:100%; font-variant-numeric:tabular-nums; }
table.levels th, table.levels td { padding:5px 10px; white-space:nowrap;
                                   border-bottom:1px solid var(--line);
                                   text-align:right; }
table.levels th:nth-child(-n+2), table.levels td:nth-child(-n+2) { text-align:left; }
table.levels td.name { font-weight:600; }
table.levels thead th { color:var(--muted); font-weight:600; font-size:12px; }
.figs { display:grid; grid-template-columns:repeat(auto-fill,minmax(520px,1fr)); gap:14px;
        margin-top:14px; }
figure { margin:0; } figure img { width:100%; border:1px solid var(--line); border-radius:6px; }
figcaption { color:var(--muted); font-size:12px; margin-top:2px; }
details.run > summary { cursor:pointer; font-weight:600; font-size:15px; padding:4px 0; }
pre.settings { background:#f3f5f8; border-radius:6px; padding:10px; overflow:auto;
               max-height:360px; font-size:12px; }
#replay-pane { position:relative; width:100%; height:480px; border:1px solid var(--line);
               border-radius:6px; overflow:hidden; background:#fff; }
.controls { display:flex; align-items:center; gap:12px; margin-top:8px; flex-wrap:wrap; }
.controls button { font:inherit; padding:4px 14px; border-radius:6px;
                   border:1px solid var(--accent);
                   background:var(--accent); color:#fff; cursor:pointer; min-width:80px; }
.controls input[type=range] { flex:1 1 300px; }
.controls .time { font-variant-numeric:tabular-nums; min-width:120px; color:var(--muted); }
.dg.ac, .dg.main { display:none !important; }
span.bad { display:block; color:#b00020; font-weight:600; font-size:12px;
           white-space:normal; max-width:420px; }
footer { color:var(--muted); font-size:12px; text-align:center; padding:12px; }
"""

_JS = """
(async function () {
  // data-replay on <body>: "ready" once the scene is loaded, "error: ..." otherwise (read by
  // the browser test and handy when debugging a report).
  function fail(message) { document.body.dataset.replay = "error: " + message; }
  window.addEventListener("error", function (e) { fail(e.message); });
  const pane = document.getElementById("replay-pane");
  if (typeof DecompressionStream === "undefined") {
    pane.textContent = "This browser cannot inflate the embedded replay (no DecompressionStream).";
    fail("no DecompressionStream");
    return;
  }
  async function inflate(b64) {
    const bin = atob(b64); const raw = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) { raw[i] = bin.charCodeAt(i); }
    const stream = new Blob([raw]).stream().pipeThrough(new DecompressionStream("gzip"));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }
  try {
    const code = await inflate(document.getElementById("replay-viewer").textContent.trim());
    (0, eval)(new TextDecoder().decode(code));
    const payload = JSON.parse(document.getElementById("replay-data").textContent);
    const all = await inflate(payload.data);
    const blobs = []; let at = 0;
    for (const n of payload.sizes) { blobs.push(all.subarray(at, at + n)); at += n; }
    start(payload.scenes, blobs);
  } catch (e) { fail(e.message || String(e)); return; }
  if (!document.body.dataset.replay) { document.body.dataset.replay = "ready"; }

  function start(scenes, blobs) {
    const viewer = new MeshCat.Viewer(pane);
    window.taskprioViewer = viewer;
    // meshcat sizes its canvas to the window height; size it to the pane instead.
    const resize = viewer.set_3d_pane_size.bind(viewer);
    viewer.set_3d_pane_size = function (w, h) {
      resize(w === undefined ? pane.offsetWidth : w, h === undefined ? pane.offsetHeight : h);
    };
    viewer.set_3d_pane_size();
    const play = document.getElementById("replay-play");
    const slider = document.getElementById("replay-time");
    const label = document.getElementById("replay-clock");
    const speed = document.getElementById("replay-speed");
    const select = document.getElementById("replay-run");
    let current = 0;
    function duration() { return scenes.length ? scenes[current].duration : 0; }
    function show(t) {
      slider.value = t;
      label.textContent = "t = " + t.toFixed(2) + " / " + duration().toFixed(2) + " s";
    }
    function load(k) {
      current = k;
      viewer.animator.pause();
      viewer.handle_command({type: "delete", path: "/meshcat/robot"});
      viewer.handle_command({type: "delete", path: "/meshcat/paths"});
      for (const c of scenes[k].commands) { viewer.handle_command_bytearray(blobs[c]); }
      // Actions that never played are not applied by the mixer: start them, stopped at 0, so
      // that the time slider poses the robot before the first Play.
      viewer.animator.play();
      viewer.animator.pause();
      viewer.animator.seek(0);
      const cam = scenes[k].camera;
      if (cam && cam.target) {
        viewer.controls.target.set(cam.target[0], cam.target[1], cam.target[2]);
        viewer.camera.position.set(cam.position[0], cam.position[1], cam.position[2]);
        viewer.controls.update(); viewer.set_dirty();
      }
      slider.max = duration(); slider.step = Math.max(duration() / 1000, 0.001);
      play.textContent = "Play"; show(0);
    }
    play.addEventListener("click", function () {
      const a = viewer.animator;
      if (a.playing) { a.pause(); play.textContent = "Play"; return; }
      if (parseFloat(slider.value) >= duration() - 1e-6) { a.reset(); }
      a.mixer.timeScale = parseFloat(speed.value);
      a.play(); play.textContent = "Pause";
    });
    speed.addEventListener("change", function () {
      viewer.animator.mixer.timeScale = parseFloat(speed.value);
    });
    slider.addEventListener("input", function () {
      const a = viewer.animator; if (a.playing) { a.pause(); play.textContent = "Play"; }
      a.seek(parseFloat(slider.value)); show(parseFloat(slider.value));
      viewer.set_dirty();
    });
    if (select) {
      select.addEventListener("change", function () { load(parseInt(select.value)); });
    }
    function tick() {
      const a = viewer.animator;
      if (a.playing) {
        const t = a.actions.reduce(function (m, x) { return Math.max(m, x.time); }, 0);
        show(t);
        if (t >= duration() - 1e-6) { a.pause(); play.textContent = "Play"; }
      }
      requestAnimationFrame(tick);
    }
    if (scenes.length) { load(0); }
    // "#t=SECONDS" in the address moves the time slider there (as a user dragging it would).
    const at = /t=([0-9.]+)/.exec(location.hash);
    if (at && scenes.length) {
      slider.value = Math.min(parseFloat(at[1]), duration());
      slider.dispatchEvent(new Event("input"));
    }
    requestAnimationFrame(tick);
  }
})();
"""


def render_report(
    *,
    title: str,
    subtitle: str,
    runs: Sequence[RunSection],
    scenes: Sequence[ReplayScene],
    comparison: Sequence[tuple[str, Mapping[str, Any]]] = (),
    comparison_figures: Mapping[str, bytes] | None = None,
    version: str = "",
    intro: str = "",
) -> str:
    """The report page as one HTML string.

    Args:
        title: page heading (the scenario name).
        subtitle: one line under it (robot, settings).
        runs: the runs, each with its metrics, figures and settings.
        scenes: 3-D replay scenes (a selector appears when there are several).
        comparison: (label, metrics) rows of a comparison table, for several runs.
        comparison_figures: PNG bytes of comparison figures by name.
        version: taskprio version shown in the footer.
        intro: a short paragraph (plain text) under the heading.
    """
    stamp = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    parts = [
        f"<header><h1>{html.escape(title)}</h1><p class='sub'>{html.escape(subtitle)}</p>"
        "</header><main>"
    ]
    if intro:
        parts.append(f"<section><p>{html.escape(intro)}</p></section>")
    if comparison:
        figs = "".join(_img(n, d) for n, d in (comparison_figures or {}).items())
        parts.append(
            f"<section><h2>Comparison</h2>{comparison_table(comparison)}"
            f"<div class='figs'>{figs}</div></section>"
        )
    if scenes:
        options = ""
        if len(scenes) > 1:
            opts = "".join(
                f"<option value='{i}'>{html.escape(s.label)}</option>" for i, s in enumerate(scenes)
            )
            options = f"<label>run <select id='replay-run'>{opts}</select></label>"
        geometry = scenes[0].geometry
        parts.append(
            "<section><h2>3-D replay</h2>"
            f"<p class='sub'>Drag to orbit, scroll to zoom. Robot drawn with {geometry}; "
            "red line: actual tool path, black dashes: desired path."
            + "".join(f" Note: {html.escape(n)}." for n in scenes[0].notes)
            + "</p>"
            "<div id='replay-pane'></div><div class='controls'>"
            "<button id='replay-play' type='button'>Play</button>"
            "<input id='replay-time' type='range' min='0' max='1' step='0.001' value='0'>"
            "<span class='time' id='replay-clock'>t = 0.00 s</span>"
            "<label>speed <select id='replay-speed'><option value='0.25'>0.25×</option>"
            "<option value='0.5'>0.5×</option><option value='1' selected>1×</option>"
            f"<option value='2'>2×</option><option value='4'>4×</option></select></label>"
            f"{options}</div></section>"
        )
    for i, run in enumerate(runs):
        parts.append(f"<section>{_run_html(run, open_=i == 0 or len(runs) == 1)}</section>")
    parts.append(
        f"</main><footer>Generated by taskprio {html.escape(version)} on {stamp}. "
        "This file is self-contained and works offline.</footer>"
    )
    body = "".join(parts)
    scripts = ""
    if scenes:
        scripts = (
            "<script type='application/octet-stream' id='replay-viewer'>"
            f"{compressed_viewer_js()}</script>"
            f"<script type='application/json' id='replay-data'>{scene_payload(list(scenes))}"
            f"</script><script>{_JS}</script>"
        )
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{html.escape(title)} – taskprio report</title><style>{_CSS}</style></head>"
        f"<body>{body}{scripts}</body></html>"
    )
