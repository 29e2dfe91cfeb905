"""Figures as self-contained SVG (no plotting dependency): they open in any browser and embed in HTML."""

from __future__ import annotations

import math
from pathlib import Path

WIDTH, HEIGHT, MARGIN = 560, 380, 60


def _ticks(lo: float, hi: float) -> list[float]:
    return [10.0**e for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)]


def loglog_svg(points: list[list[float]], path: Path, xlabel: str, ylabel: str, title: str) -> None:
    """Write a log-log scatter of (x, y) points with a slope -1/2 reference line through their first point.

    Args:
        points: [x, y, ...] rows (extra columns ignored); x and y must be positive.
        path: The SVG file to write.
        xlabel: Label of the x axis.
        ylabel: Label of the y axis, with its unit.
        title: Title above the plot.
    """
    pts = [(float(p[0]), float(p[1])) for p in points if p[0] > 0 and p[1] > 0]
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    x0, x1 = min(xs) / 1.5, max(xs) * 1.5
    y0, y1 = min(ys) / 2, max(ys) * 2

    def sx(x: float) -> float:
        return MARGIN + (WIDTH - 2 * MARGIN) * (math.log10(x) - math.log10(x0)) / (
            math.log10(x1) - math.log10(x0)
        )

    def sy(y: float) -> float:
        return (
            HEIGHT
            - MARGIN
            - (HEIGHT - 2 * MARGIN) * (math.log10(y) - math.log10(y0)) / (math.log10(y1) - math.log10(y0))
        )

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" font-family="sans-serif" font-size="12">',
        f'<text x="{WIDTH / 2}" y="20" text-anchor="middle" font-size="14">{title}</text>',
        f'<rect x="{MARGIN}" y="{MARGIN}" width="{WIDTH - 2 * MARGIN}" height="{HEIGHT - 2 * MARGIN}" fill="none" stroke="#444"/>',
    ]
    for t in _ticks(x0, x1):
        if x0 <= t <= x1:
            parts.append(
                f'<line x1="{sx(t):.1f}" y1="{HEIGHT - MARGIN}" x2="{sx(t):.1f}" y2="{MARGIN}" stroke="#ddd"/>'
            )
            parts.append(
                f'<text x="{sx(t):.1f}" y="{HEIGHT - MARGIN + 16}" text-anchor="middle">{t:g}</text>'
            )
    for t in _ticks(y0, y1):
        if y0 <= t <= y1:
            parts.append(
                f'<line x1="{MARGIN}" y1="{sy(t):.1f}" x2="{WIDTH - MARGIN}" y2="{sy(t):.1f}" stroke="#ddd"/>'
            )
            parts.append(f'<text x="{MARGIN - 6}" y="{sy(t) + 4:.1f}" text-anchor="end">{t:g}</text>')
    ref = [(x, pts[0][1] * math.sqrt(pts[0][0] / x)) for x in (pts[0][0], xs[-1])]
    parts.append(
        f'<line x1="{sx(ref[0][0]):.1f}" y1="{sy(ref[0][1]):.1f}" x2="{sx(ref[1][0]):.1f}" y2="{sy(ref[1][1]):.1f}" '
        'stroke="#c33" stroke-dasharray="5,4"/>'
    )
    parts.extend(f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="4" fill="#26a"/>' for x, y in pts)
    parts.append(f'<text x="{WIDTH / 2}" y="{HEIGHT - 14}" text-anchor="middle">{xlabel}</text>')
    parts.append(
        f'<text x="16" y="{HEIGHT / 2}" transform="rotate(-90 16 {HEIGHT / 2})" text-anchor="middle">{ylabel}</text>'
    )
    parts.append(
        f'<text x="{WIDTH - MARGIN}" y="{MARGIN - 8}" text-anchor="end" fill="#c33">dashed: 1/sqrt(n)</text>'
    )
    parts.append("</svg>")
    path.write_text("\n".join(parts) + "\n")
