"""The HTML report: one self-contained file (no network, no external scripts) that opens offline.

It holds the headline (pass/fail against the tolerance, mean and max error, coverage), a deviation
colour map that can be turned and zoomed (WebGL, subsampled) with the background in grey, the unseen
surface and labels at the worst points and check points, three static views, a histogram with the
tolerance band, the statistics, the worst regions, the check points, cross-sections against the
nominal profile, the predicted uncertainty against the actual error, and the inputs (recording,
calibration and part pose in mm and degrees, settings as tables, stage timings, versions). Every
colour map has a legend with its unit.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cellscan.reports.figures import (
    colour_bar_svg,
    histogram_svg,
    scatter_svg,
    section_svg,
    views_svg,
)

VIEW_POINTS = 60_000  # points in the 3D view: enough to read the part, small enough to load fast
BACKGROUND_POINTS = 15_000  # background points in the 3D view: context, not detail
UNSEEN_POINTS = 15_000  # uncovered surface samples in the 3D view
WORST_LINK_M = 0.005  # out-of-tolerance points this close belong to one region
MISSED_RGB = (255, 170, 0)  # visible surface without a measured point
HIDDEN_RGB = (90, 70, 150)  # surface no recorded pose could see


@dataclass(frozen=True)
class SectionView:
    """A cross-section in plane coordinates (m): nominal segments (K, 2, 2), measured points (M, 2)."""

    label: str
    nominal: np.ndarray
    measured: np.ndarray
    deviation: np.ndarray


@dataclass(frozen=True)
class ReportView:
    """The per-point data the page shows (base frame, metres).

    Attributes:
        points: (N, 3) the cloud.
        deviation: (N,) deviation from the reference.
        kept: (N,) the part's points within the comparison distance.
        background: (N,) support and outside-the-box points.
        rgb: (N, 3) colours of the deviation map.
        uncertainty: (N,) predicted uncertainty (NaN: none).
        bound95: (N,) predicted 95 % bound (NaN: none).
        samples: (M, 3) reference surface samples.
        covered: (M,) a measured point lies near the sample.
        visible: (M,) a recorded pose could see the sample (None: unknown).
        check_points: Readings at the user's check points.
        sections: Cross-sections.
    """

    points: np.ndarray
    deviation: np.ndarray
    kept: np.ndarray
    background: np.ndarray
    rgb: np.ndarray
    uncertainty: np.ndarray
    bound95: np.ndarray
    samples: np.ndarray
    covered: np.ndarray
    visible: np.ndarray | None = None
    check_points: list[dict[str, Any]] = field(default_factory=list)
    sections: list[SectionView] = field(default_factory=list)


def transform_text(matrix: np.ndarray) -> str:
    """A rigid transform as ``x, y, z`` in mm and roll, pitch, yaw in degrees (fixed axes x-y-z)."""
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    x, y, z = m[:3, 3] * 1e3
    roll, pitch, yaw = Rotation.from_matrix(m[:3, :3]).as_euler("xyz", degrees=True)
    return (
        f"x {x:+.2f} mm, y {y:+.2f} mm, z {z:+.2f} mm; "
        f"roll {roll + 0.0:+.3f}°, pitch {pitch + 0.0:+.3f}°, yaw {yaw + 0.0:+.3f}°"
    )


def _versions() -> dict[str, str]:
    out = {}
    for name in ("cellscan", "numpy", "open3d", "pyarrow", "rosbags", "numba", "pin", "pycolmap"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def _subsample(n: int, limit: int, seed: int = 0) -> np.ndarray:
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=limit, replace=False))


def worst_regions(
    points: np.ndarray, deviation: np.ndarray, tolerance_m: float, top: int = 5
) -> list[dict[str, Any]]:
    """Regions of out-of-tolerance points, worst first: centre (mm), worst point, points, max and mean.

    A region is a connected group of out-of-tolerance points, each within :data:`WORST_LINK_M` of
    another: a defect is one region wherever it falls, where fixed cells would split it.
    """
    bad = np.flatnonzero(np.abs(deviation) > tolerance_m)
    if not len(bad):
        return []
    pairs = cKDTree(points[bad]).query_pairs(WORST_LINK_M, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(bad), len(bad)))
    _, inverse = connected_components(graph, directed=False)
    counts = np.bincount(inverse)
    magnitude = np.abs(deviation[bad])
    worst = np.zeros(len(counts))
    np.maximum.at(worst, inverse, magnitude)
    total = np.bincount(inverse, weights=magnitude, minlength=len(counts))
    centres = np.stack([np.bincount(inverse, weights=points[bad][:, k]) for k in range(3)], axis=1)
    order = np.lexsort((centres[:, 0] / counts, -(counts * worst)))[:top]  # ties: by position
    rows = []
    for i in order:
        members = bad[inverse == i]
        peak = members[int(np.argmax(np.abs(deviation[members])))]
        rows.append(
            {
                "centre_mm": [round(float(c) * 1e3, 1) for c in centres[i] / counts[i]],
                "worst_point_m": points[peak].tolist(),
                "worst_mm": round(float(deviation[peak]) * 1e3, 3),
                "points": int(counts[i]),
                "max_mm": round(float(worst[i]) * 1e3, 3),
                "mean_mm": round(float(total[i] / counts[i]) * 1e3, 3),
            }
        )
    return rows


def _view_data(view: ReportView, labels: list[tuple[str, np.ndarray]]) -> dict[str, Any]:
    """The 3D view's points (part, background, unseen surface) in unit coordinates, and its labels."""
    part = _subsample(int(view.kept.sum()), VIEW_POINTS)
    back = _subsample(int(view.background.sum()), BACKGROUND_POINTS, seed=3)
    unseen = ~view.covered
    unseen_rgb = np.where(
        (view.visible if view.visible is not None else np.ones(len(unseen), bool))[unseen][:, None],
        np.array(MISSED_RGB, np.uint8),
        np.array(HIDDEN_RGB, np.uint8),
    )
    gap = _subsample(int(unseen.sum()), UNSEEN_POINTS, seed=4)
    p = np.concatenate(
        [view.points[view.kept][part], view.points[view.background][back], view.samples[unseen][gap]]
    )
    rgb = np.concatenate(
        [view.rgb[view.kept][part], view.rgb[view.background][back], unseen_rgb[gap]]
    ).astype(np.uint8)
    framed = view.points[view.kept]  # the view is framed on the part
    centre = (framed.max(axis=0) + framed.min(axis=0)) / 2
    scale = float(np.max(framed.max(axis=0) - framed.min(axis=0))) or 1.0
    unit = ((p - centre) / scale).astype("<f4")
    return {
        "positions": base64.b64encode(unit.tobytes()).decode(),
        "colours": base64.b64encode(np.ascontiguousarray(rgb).tobytes()).decode(),
        "count": len(p),
        "size_mm": scale * 1e3,
        "labels": [
            {"text": text, "at": ((position - centre) / scale).round(6).tolist()} for text, position in labels
        ],
    }


def _cell(value: Any) -> str:
    """A table cell: nested settings become a table, lists of numbers stay on one line."""
    if isinstance(value, dict):
        return _table([(str(k), v) for k, v in value.items()])
    return html.escape(value if isinstance(value, str) else json.dumps(value))


def _table(rows: list[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _stats_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    names = [
        ("points compared", "points", "{:d}"),
        ("no data (beyond the comparison distance)", "no_data", "{:d}"),
        ("frames merged", "frames", "{:d}"),
        ("mean (signed)", "mean_mm", "{:+.3f} mm"),
        ("mean |deviation|", "mean_abs_mm", "{:.3f} mm"),
        ("RMS", "rms_mm", "{:.3f} mm"),
        ("standard deviation", "std_mm", "{:.3f} mm"),
        ("median |deviation|", "p50_mm", "{:.3f} mm"),
        ("p95 |deviation|", "p95_mm", "{:.3f} mm"),
        ("p99 |deviation|", "p99_mm", "{:.3f} mm"),
        ("max |deviation|", "max_mm", "{:.3f} mm"),
        ("within tolerance", "within_tolerance", "{:.2%}"),
        ("coverage of the surface the poses could see", "coverage_visible", "{:.1%}"),
        ("share of the surface the poses could see", "visible_surface", "{:.1%}"),
        ("coverage of the whole reference surface", "coverage", "{:.1%}"),
    ]
    rows = [(label, fmt.format(s[key])) for label, key, fmt in names if s.get(key) is not None]
    if "background" in s:
        b = s["background"]
        rows.insert(
            2,
            (
                "background set apart (grey)",
                f"{b['removed']:d}: {b['support']:d} on the support plane, {b['outside_box']:d} outside the box",
            ),
        )
    return rows


CSS = """
body{font-family:system-ui,sans-serif;margin:0;color:#222;background:#fafafa}
header{padding:18px 28px;color:#fff}.pass{background:#1b7f3b}.fail{background:#b3261e}
header h1{margin:0 0 4px;font-size:26px}header p{margin:0;font-size:16px}
main{padding:12px 28px;display:grid;grid-template-columns:minmax(420px,1fr) minmax(380px,1fr);gap:18px}
section{background:#fff;border:1px solid #ddd;border-radius:6px;padding:12px 16px}
section.wide{grid-column:1/-1}h2{font-size:17px;margin:0 0 8px}
table{border-collapse:collapse;font-size:14px}th,td{padding:3px 10px;border-bottom:1px solid #eee;text-align:left}
th{font-weight:600;color:#555}canvas{width:100%;height:440px;background:#20242a;border-radius:4px;cursor:grab}
.note{font-size:13px;color:#666}code{font-size:12px}
.viewwrap{position:relative}#labels{position:absolute;inset:0;pointer-events:none;overflow:hidden}
.label{position:absolute;transform:translate(6px,-50%);font-size:11px;color:#fff;background:rgba(0,0,0,.65);
padding:1px 4px;border-radius:3px;white-space:nowrap}.label::before{content:"";position:absolute;left:-6px;top:50%;
width:5px;height:5px;margin-top:-3px;border-radius:50%;background:#ffd400}
.swatch{display:inline-block;width:10px;height:10px;border:1px solid #888;margin:0 4px 0 10px}
"""

VIEWER_JS = """
(function(){
const data = JSON.parse(document.getElementById('view-data').textContent);
const canvas = document.getElementById('view');
const gl = canvas.getContext('webgl', {antialias: true});
if (!gl) { document.getElementById('view-status').textContent = 'WebGL is not available in this browser.'; return; }
function bytes(b64){ const s = atob(b64); const a = new Uint8Array(s.length); for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i); return a; }
const pos = new Float32Array(bytes(data.positions).buffer);
const col = bytes(data.colours);
function shader(type, src){ const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s)); return s; }
const prog = gl.createProgram();
gl.attachShader(prog, shader(gl.VERTEX_SHADER,
  'attribute vec3 p; attribute vec3 c; uniform mat4 m; uniform float s; varying vec3 v;' +
  'void main(){ gl_Position = m * vec4(p, 1.0); gl_PointSize = s; v = c; }'));
gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
  'precision mediump float; varying vec3 v; void main(){ gl_FragColor = vec4(v, 1.0); }'));
gl.linkProgram(prog); gl.useProgram(prog);
function buffer(array, name, size, type, normalised){ const b = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, b);
  gl.bufferData(gl.ARRAY_BUFFER, array, gl.STATIC_DRAW); const l = gl.getAttribLocation(prog, name);
  gl.enableVertexAttribArray(l); gl.vertexAttribPointer(l, size, type, normalised, 0, 0); }
buffer(pos, 'p', 3, gl.FLOAT, false); buffer(col, 'c', 3, gl.UNSIGNED_BYTE, true);
let yaw = 0.6, pitch = -0.9, dist = 2.2;
function matrix(){ const w = canvas.width, h = canvas.height, f = 1 / Math.tan(0.35), a = w / h, n = 0.05, fa = 20;
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const r = [cy, -sy * cp, sy * sp, sy, cy * cp, -cy * sp, 0, sp, cp];  // robot z up, looking from above-front
  const v = [r[0], r[1], r[2], 0, r[3], r[4], r[5], 0, r[6], r[7], r[8], 0, 0, 0, -dist, 1];
  const p = [f / a, 0, 0, 0, 0, f, 0, 0, 0, 0, (fa + n) / (n - fa), -1, 0, 0, 2 * fa * n / (n - fa), 0];
  const m = new Float32Array(16);
  for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) { let s = 0; for (let k = 0; k < 4; k++) s += p[k * 4 + j] * v[i * 4 + k]; m[i * 4 + j] = s; }
  return m; }
function draw(){ const dpr = window.devicePixelRatio || 1;
  canvas.width = canvas.clientWidth * dpr; canvas.height = canvas.clientHeight * dpr;
  gl.viewport(0, 0, canvas.width, canvas.height); gl.clearColor(0.125, 0.141, 0.165, 1); gl.enable(gl.DEPTH_TEST);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  gl.uniformMatrix4fv(gl.getUniformLocation(prog, 'm'), false, matrix());
  gl.uniform1f(gl.getUniformLocation(prog, 's'), 2.0 * dpr);
  gl.drawArrays(gl.POINTS, 0, data.count);
  place(matrix());
  document.body.dataset.rendered = 'yes'; }
const labels = data.labels.map(l => { const d = document.createElement('div'); d.className = 'label';
  d.textContent = l.text; document.getElementById('labels').appendChild(d); return d; });
function place(m){ const w = canvas.clientWidth, h = canvas.clientHeight;
  data.labels.forEach((l, k) => { const c = [0, 0, 0, 0];
    for (let j = 0; j < 4; j++) c[j] = m[j] * l.at[0] + m[4 + j] * l.at[1] + m[8 + j] * l.at[2] + m[12 + j];
    const el = labels[k]; if (c[3] <= 0) { el.style.display = 'none'; return; }
    el.style.display = ''; el.style.left = ((c[0] / c[3] + 1) / 2 * w) + 'px'; el.style.top = ((1 - c[1] / c[3]) / 2 * h) + 'px'; }); }
let drag = null;
canvas.addEventListener('mousedown', e => { drag = [e.clientX, e.clientY]; });
window.addEventListener('mouseup', () => { drag = null; });
window.addEventListener('mousemove', e => { if (!drag) return; yaw += (e.clientX - drag[0]) * 0.01;
  pitch = Math.max(-3.1, Math.min(0.0, pitch + (e.clientY - drag[1]) * 0.01)); drag = [e.clientX, e.clientY]; draw(); });
canvas.addEventListener('wheel', e => { e.preventDefault(); dist = Math.max(0.3, Math.min(8, dist * Math.exp(e.deltaY * 0.001))); draw(); }, {passive: false});
window.addEventListener('resize', draw);
draw();
document.getElementById('view-status').textContent = data.count + ' points shown (drag to turn, wheel to zoom); the part is ' + data.size_mm.toFixed(0) + ' mm across.';
})();
"""


def _labels(worst: list[dict[str, Any]], checks: list[dict[str, Any]]) -> list[tuple[str, np.ndarray]]:
    out = [(f"#{i + 1} {w['worst_mm']:+.2f} mm", np.asarray(w["worst_point_m"])) for i, w in enumerate(worst)]
    for c in checks:
        value = "no data" if c["deviation_mm"] is None else f"{c['deviation_mm']:+.3f} mm"
        out.append((f"{c['name']} {value}", np.asarray(c["position_m"])))
    return out


def _check_rows(checks: list[dict[str, Any]], tol_mm: float) -> str:
    if not checks:
        return ""
    rows = []
    for c in checks:
        d = c["deviation_mm"]
        verdict = "no data" if d is None else "within" if abs(d) <= tol_mm else "OUT"
        value = "—" if d is None else f"{d:+.3f}"
        xyz = ", ".join(f"{v * 1e3:.1f}" for v in c["position_m"])
        rows.append(
            f"<tr><td>{html.escape(c['name'])}</td><td>{xyz}</td><td>{value}</td><td>{c['points']}</td><td>{verdict}</td></tr>"
        )
    return (
        "<section><h2>Check points</h2><table><tr><th>name</th><th>position (mm, robot base)</th>"
        "<th>deviation (mm)</th><th>points</th><th>±tolerance</th></tr>" + "".join(rows) + "</table>"
        "<p class=note>The median deviation of the measured points within 2 mm of each point.</p></section>"
    )


def _section_html(view: ReportView, summary: dict[str, Any], limit_mm: float) -> str:
    parts = []
    for s, stats in zip(view.sections, summary.get("sections", []), strict=True):
        figure = section_svg(s.nominal * 1e3, s.measured * 1e3, s.deviation * 1e3, limit_mm)
        if stats["points"]:
            line = (
                f"{stats['points']} measured points within 1 mm of the plane: max |deviation| "
                f"{stats['max_mm']:.3f} mm, mean {stats['mean_abs_mm']:.3f} mm, {stats['within_tolerance']:.1%} within tolerance."
            )
        else:
            line = "No measured point within 1 mm of the plane."
        parts.append(
            f"<section class=wide><h2>Section {html.escape(s.label)}</h2>{figure}<p class=note>{line} "
            "Black: the nominal profile; dots: the measured points coloured by deviation.</p></section>"
        )
    return "".join(parts)


def render_report(path: Path, summary: dict[str, Any], view: ReportView, inputs: dict[str, Any]) -> None:
    """Write the self-contained HTML report."""
    kept = view.kept
    tol_mm = summary["tolerance_mm"]
    limit_mm = 2 * tol_mm
    verdict = "PASS" if summary["pass"] else "FAIL"
    deviation, points, rgb = view.deviation, view.points, view.rgb
    uncertainty, bound95 = view.uncertainty, view.bound95
    dev_mm = deviation[kept] * 1e3
    worst = worst_regions(points[kept], deviation[kept], tol_mm / 1e3)
    data = _view_data(view, _labels(worst, view.check_points))
    honest = np.isfinite(bound95[kept])
    within_bound = (
        float(np.mean(np.abs(deviation[kept][honest]) <= bound95[kept][honest])) if honest.any() else math.nan
    )
    sample = _subsample(int(kept.sum()), 4000, seed=1)
    uncertainty_svg = scatter_svg(
        uncertainty[kept][sample] * 1e3,
        np.abs(dev_mm[sample]),
        "predicted uncertainty 0.68 σ/√n + ω (mm)",
        "|deviation| (mm)",
        "predicted uncertainty against the actual error",
    )
    worst_rows = (
        "".join(
            f"<tr><td>{i + 1}</td><td>{w['centre_mm']}</td><td>{w['worst_mm']:+.3f}</td><td>{w['points']}</td><td>{w['max_mm']:.3f}</td><td>{w['mean_mm']:.3f}</td></tr>"
            for i, w in enumerate(worst)
        )
        or "<tr><td colspan=6>no point is out of tolerance</td></tr>"
    )
    best_fit = summary.get("best_fit")
    fit_html = ""
    if best_fit:
        matrix = np.asarray(best_fit["transform"]).reshape(4, 4)
        fit_html = (
            "<section><h2>After best-fit alignment (ICP)</h2>"
            + _table(_stats_rows(best_fit))
            + "<p class=note>Transform from the cloud as registered by the robot to the best fit (m):</p><pre>"
            + "\n".join(" ".join(f"{v:+.6f}" for v in row) for row in matrix)
            + "</pre></section>"
        )
    legend = colour_bar_svg(-limit_mm, limit_mm, "deviation (mm); grey: no data")
    keys = (
        "<p class=note><span class=swatch style='background:#b0b0b0'></span>background (support, outside the box)"
        f"<span class=swatch style='background:rgb{MISSED_RGB}'></span>visible surface not measured"
        f"<span class=swatch style='background:rgb{HIDDEN_RGB}'></span>surface no pose could see; labels: "
        "the worst points (#) and the check points</p>"
    )
    cover = summary.get("coverage_visible")
    cover_text = (
        f"coverage {cover:.1%} of the visible surface ({summary['coverage']:.1%} of the whole)"
        if cover is not None
        else f"coverage {summary['coverage']:.1%} of the surface"
    )
    body = f"""
<header class="{verdict.lower()}"><h1>{verdict} — {html.escape(str(summary["reference"]["path"]))}</h1>
<p>tolerance ±{tol_mm:.3f} mm: {summary["within_tolerance"]:.1%} of {summary["points"]} points within
(pass needs {summary.get("pass_share", 0.99):.0%}); mean {summary["mean_mm"]:+.3f} mm, max {summary["max_mm"]:.3f} mm,
p95 {summary["p95_mm"]:.3f} mm; {cover_text}</p></header>
<main>
<section><h2>Deviation, in 3D</h2><div class=viewwrap><canvas id="view"></canvas><div id="labels"></div></div><p id="view-status" class=note>loading…</p>{legend}{keys}</section>
<section><h2>Statistics</h2>{_table(_stats_rows(summary))}
<p class=note>Deviation is {"signed (positive outside the reference)" if summary["signed"] else "unsigned"}; {summary["reference"]["kind"]} reference.
Points farther than {summary["max_distance_mm"]:.1f} mm are no data: counted, not averaged in.
Background (the support plane under the part, points outside the part's box grown by that distance) is set apart before any statistic.</p></section>
<section class=wide><h2>Static views</h2>{views_svg(points[kept], rgb[kept])}{legend}</section>
<section><h2>Histogram</h2>{histogram_svg(dev_mm, tol_mm, "deviation (mm)")}
<p class=note>Shaded: the tolerance band ±{tol_mm:.3f} mm.</p></section>
<section><h2>Worst regions</h2><table><tr><th>#</th><th>centre (mm, robot base)</th><th>worst (mm)</th><th>points out of tolerance</th><th>max (mm)</th><th>mean |dev| (mm)</th></tr>{worst_rows}</table>
<p class=note>Out-of-tolerance points linked within {WORST_LINK_M * 1e3:.0f} mm form a region; ranked by count × max.</p></section>
{_check_rows(view.check_points, tol_mm)}{_section_html(view, summary, limit_mm)}
<section><h2>Uncertainty against the actual error</h2>{uncertainty_svg}
<p class=note>Share of points whose deviation is within their predicted 95 % bound (1.96 σ/√n + ω): {within_bound:.1%}.</p></section>
{fit_html}
<section class=wide><h2>Inputs</h2>{_table(list(inputs.items()))}
{_table([(k, v) for k, v in _versions().items()])}</section>
</main>
<script type="application/json" id="view-data">{json.dumps(data)}</script>
<script>{VIEWER_JS}</script>
"""
    page = f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>cellscan report — {verdict}</title><style>{CSS}</style></head><body>{body}</body></html>\n"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(page)
    tmp.replace(path)
