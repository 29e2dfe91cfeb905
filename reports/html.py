"""The HTML report: one self-contained file (no network, no external scripts) that opens offline.

It holds the headline (pass/fail against the tolerance, mean and max error), a deviation colour map
that can be turned and zoomed (WebGL, subsampled), three static views, a histogram with the tolerance
band, the statistics, the worst regions, the predicted uncertainty against the actual error, and the
inputs (recording, calibration, cell settings, stage timings, versions). Every colour map has a legend
with its unit.
"""

from __future__ import annotations

import base64
import html
import json
import math
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from cellscan.reports.figures import colour_bar_svg, histogram_svg, scatter_svg, views_svg

VIEW_POINTS = 60_000  # points in the 3D view: enough to read the part, small enough to load fast
WORST_CELL_M = 0.010  # worst regions are 10 mm cells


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
    """Clusters (10 mm cells) of out-of-tolerance points, worst first: centre (mm), points, max and mean."""
    bad = np.abs(deviation) > tolerance_m
    if not bad.any():
        return []
    cells = np.floor(points[bad] / WORST_CELL_M).astype(np.int64)
    keys, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    magnitude = np.abs(deviation[bad])
    worst = np.zeros(len(keys))
    np.maximum.at(worst, inverse, magnitude)
    total = np.bincount(inverse, weights=magnitude, minlength=len(keys))
    order = np.argsort(-(counts * worst))[:top]
    rows = []
    for i in order:
        centre = points[bad][inverse == i].mean(axis=0)
        rows.append(
            {
                "centre_mm": [round(float(c) * 1e3, 1) for c in centre],
                "points": int(counts[i]),
                "max_mm": round(float(worst[i]) * 1e3, 3),
                "mean_mm": round(float(total[i] / counts[i]) * 1e3, 3),
            }
        )
    return rows


def _view_data(points: np.ndarray, rgb: np.ndarray) -> dict[str, Any]:
    pick = _subsample(len(points), VIEW_POINTS)
    p = points[pick]
    centre = (p.max(axis=0) + p.min(axis=0)) / 2
    scale = float(np.max(p.max(axis=0) - p.min(axis=0))) or 1.0
    unit = ((p - centre) / scale).astype("<f4")
    return {
        "positions": base64.b64encode(unit.tobytes()).decode(),
        "colours": base64.b64encode(np.ascontiguousarray(rgb[pick], dtype=np.uint8).tobytes()).decode(),
        "count": len(pick),
        "size_mm": scale * 1e3,
    }


def _table(rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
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
        ("coverage of the reference", "coverage", "{:.1%}"),
    ]
    return [(label, fmt.format(s[key])) for label, key, fmt in names if key in s]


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
  document.body.dataset.rendered = 'yes'; }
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


def render_report(
    path: Path,
    summary: dict[str, Any],
    points: np.ndarray,
    deviation: np.ndarray,
    kept: np.ndarray,
    rgb: np.ndarray,
    uncertainty: np.ndarray,
    bound95: np.ndarray,
    inputs: dict[str, Any],
) -> None:
    """Write the self-contained HTML report."""
    tol_mm = summary["tolerance_mm"]
    limit_mm = 2 * tol_mm
    verdict = "PASS" if summary["pass"] else "FAIL"
    dev_mm = deviation[kept] * 1e3
    view = _view_data(points[kept], rgb[kept])
    worst = worst_regions(points[kept], deviation[kept], tol_mm / 1e3)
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
            f"<tr><td>{i + 1}</td><td>{w['centre_mm']}</td><td>{w['points']}</td><td>{w['max_mm']:.3f}</td><td>{w['mean_mm']:.3f}</td></tr>"
            for i, w in enumerate(worst)
        )
        or "<tr><td colspan=5>no point is out of tolerance</td></tr>"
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
    body = f"""
<header class="{verdict.lower()}"><h1>{verdict} — {html.escape(str(summary["reference"]["path"]))}</h1>
<p>tolerance ±{tol_mm:.3f} mm: {summary["within_tolerance"]:.1%} of {summary["points"]} points within
(pass needs {summary.get("pass_share", 0.99):.0%}); mean {summary["mean_mm"]:+.3f} mm, max {summary["max_mm"]:.3f} mm,
p95 {summary["p95_mm"]:.3f} mm; coverage {summary["coverage"]:.1%}</p></header>
<main>
<section><h2>Deviation, in 3D</h2><canvas id="view"></canvas><p id="view-status" class=note>loading…</p>{legend}</section>
<section><h2>Statistics</h2>{_table(_stats_rows(summary))}
<p class=note>Deviation is {"signed (positive outside the reference)" if summary["signed"] else "unsigned"}; {summary["reference"]["kind"]} reference.
Points farther than {summary["max_distance_mm"]:.1f} mm are no data: counted, not averaged in.</p></section>
<section class=wide><h2>Static views</h2>{views_svg(points[kept], rgb[kept])}{legend}</section>
<section><h2>Histogram</h2>{histogram_svg(dev_mm, tol_mm, "deviation (mm)")}
<p class=note>Shaded: the tolerance band ±{tol_mm:.3f} mm.</p></section>
<section><h2>Worst regions</h2><table><tr><th>#</th><th>centre (mm, robot base)</th><th>points out of tolerance</th><th>max (mm)</th><th>mean |dev| (mm)</th></tr>{worst_rows}</table>
<p class=note>Out-of-tolerance points grouped in {WORST_CELL_M * 1e3:.0f} mm cells, ranked by count × max.</p></section>
<section><h2>Uncertainty against the actual error</h2>{uncertainty_svg}
<p class=note>Share of points whose deviation is within their predicted 95 % bound (1.96 σ/√n + ω): {within_bound:.1%}.</p></section>
{fit_html}
<section class=wide><h2>Inputs</h2>{_table([(k, json.dumps(v) if not isinstance(v, str) else v) for k, v in inputs.items()])}
{_table([(k, v) for k, v in _versions().items()])}</section>
</main>
<script type="application/json" id="view-data">{json.dumps(view)}</script>
<script>{VIEWER_JS}</script>
"""
    page = f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>cellscan report — {verdict}</title><style>{CSS}</style></head><body>{body}</body></html>\n"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(page)
    tmp.replace(path)
