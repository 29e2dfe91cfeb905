"""The calibration report: one self-contained HTML file (inline SVG, no scripts, opens offline).

It shows the result and its 95 % bounds, the observability of each direction (relative singular values
and each parameter's bound against its limit), the residuals of every view before and after, and the
point-to-plane error map of the views before and after, seen from above in the base frame.
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cellscan.reports.figures import colour_bar_svg, colours

MAP_POINTS = 3000  # points per error map: enough to see each view's tilt, small enough to open fast


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _bars(labels: Sequence[str], before: np.ndarray, after: np.ndarray, unit: str) -> str:
    """Horizontal bars per view: before (grey) and after (blue)."""
    w, row, left = 640, 16, 110
    top = float(max(np.max(before, initial=0.0), np.max(after, initial=0.0), 1e-9))
    h = row * len(labels) + 40
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="10">'
    ]
    for i, label in enumerate(labels):
        y = 20 + i * row
        parts.append(f'<text x="{left - 6}" y="{y + 11}" text-anchor="end">{html.escape(label)}</text>')
        for value, colour, dy in ((before[i], "#bbb", 0), (after[i], "#3b6ea5", 7)):
            parts.append(
                f'<rect x="{left}" y="{y + dy}" width="{(w - left - 80) * value / top:.1f}" height="6" fill="{colour}"/>'
            )
        parts.append(f'<text x="{w - 76}" y="{y + 11}">{before[i]:.3f} / {after[i]:.3f}</text>')
    parts.append(
        f'<text x="{left}" y="12">RMS point-to-plane distance ({unit}): grey before, blue after</text></svg>'
    )
    return "".join(parts)


def _map(xy: np.ndarray, error_m: np.ndarray, limit_m: float, title: str) -> str:
    """Points seen from above, coloured by their signed distance to the plane."""
    size, m = 300, 20
    if len(xy) > MAP_POINTS:
        keep = np.linspace(0, len(xy) - 1, MAP_POINTS).round().astype(int)
        xy, error_m = xy[keep], error_m[keep]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-6))
    rgb = colours(error_m, limit_m).astype(int)
    dots = "".join(
        f'<rect x="{m + (size - 2 * m) * (p[0] - lo[0]) / span:.1f}" y="{size - m - (size - 2 * m) * (p[1] - lo[1]) / span:.1f}" width="2" height="2" fill="rgb({c[0]},{c[1]},{c[2]})"/>'
        for p, c in zip(xy, rgb, strict=True)
    )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" font-family="sans-serif" font-size="12">'
        f'<text x="{size / 2}" y="14" text-anchor="middle">{html.escape(title)}</text>{dots}</svg>'
    )


def render_calibration(
    path: Path,
    summary: Mapping[str, Any],
    rows: Sequence[Sequence[str]],
    views: Sequence[str],
    rms_before_m: np.ndarray,
    rms_after_m: np.ndarray,
    xy: np.ndarray,
    before_m: np.ndarray,
    after_m: np.ndarray,
    observability: Sequence[Sequence[str]],
    singular_values: Sequence[float],
) -> None:
    """Write the calibration report.

    Args:
        path: The HTML file.
        summary: Headline lines (label -> text).
        rows: The estimated parameters: name, value, 95 % bound, status.
        views: View labels.
        rms_before_m: Per view RMS distance to the plane with the initial guess.
        rms_after_m: The same after calibration.
        xy: (N, 2) base-frame x, y of the points (after calibration).
        before_m: Their signed distances before.
        after_m: And after.
        observability: Per parameter: name, 1 sigma, 95 % bound, limit, verdict.
        singular_values: Relative singular values of the unit-scaled Jacobian.
    """
    limit = float(max(np.percentile(np.abs(before_m), 99), 1e-4)) if len(before_m) else 1e-3
    sv = ", ".join(f"{v:.2e}" for v in singular_values)
    head = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(str(v))}</li>" for k, v in summary.items())
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>cellscan calibration</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}</style></head><body>
<h1>Hand-eye calibration from a plane</h1><ul>{head}</ul>
<h2>Result</h2>{_table(["parameter", "value", "95 % bound", "status"], rows)}
<h2>Observability</h2><p>Relative singular values of the unit-scaled Jacobian (1 mm, 0.01 deg, 0.1 %, 1 ms
per unit): {sv}</p>{_table(["parameter", "1 sigma", "95 % bound", "limit", "verdict"], observability)}
<h2>Residuals per view</h2>{_bars(views, rms_before_m * 1e3, rms_after_m * 1e3, "mm")}
<h2>Point-to-plane error, seen from above</h2><div>{_map(xy, before_m, limit, "before")}{_map(xy, after_m, limit, "after")}</div>
{colour_bar_svg(-limit * 1e3, limit * 1e3, "signed distance to the plane (mm)")}
</body></html>
"""
    path.write_text(page)
