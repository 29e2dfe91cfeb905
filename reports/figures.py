"""Figures as self-contained SVG (no plotting dependency): they open in any browser and embed in HTML."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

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
    # The reference line runs from the first point to the last x; the frame holds all of it.
    ref = [(x, pts[0][1] * math.sqrt(pts[0][0] / x)) for x in (pts[0][0], xs[-1])]
    x0, x1 = min(xs) / 1.5, max(xs) * 1.5
    y0, y1 = min(*ys, ref[1][1]) / 2, max(ys) * 2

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


def _rgb(c: np.ndarray) -> str:
    return f"rgb({int(c[0])},{int(c[1])},{int(c[2])})"


def colour_bar_svg(lo: float, hi: float, label: str, width: int = 360) -> str:
    """A horizontal blue-white-red colour bar from ``lo`` to ``hi`` with its label (unit included)."""
    stops = "".join(
        f'<stop offset="{o}" stop-color="{c}"/>'
        for o, c in (("0", "rgb(33,102,172)"), ("0.5", "white"), ("1", "rgb(178,24,43)"))
    )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="46" font-family="sans-serif" font-size="11">'
        f'<defs><linearGradient id="cb">{stops}</linearGradient></defs>'
        f'<rect x="10" y="4" width="{width - 20}" height="14" fill="url(#cb)" stroke="#888"/>'
        f'<text x="10" y="31">{lo:+.3f}</text><text x="{width / 2}" y="31" text-anchor="middle">0</text>'
        f'<text x="{width - 10}" y="31" text-anchor="end">{hi:+.3f}</text>'
        f'<text x="{width / 2}" y="44" text-anchor="middle">{label}</text></svg>'
    )


def histogram_svg(values: np.ndarray, tolerance: float, label: str, bins: int = 60) -> str:
    """Histogram of values with the tolerance band shaded."""
    w, h, m = 460, 260, 44
    span = max(float(np.percentile(np.abs(values), 99.5)) if len(values) else 1.0, 1.5 * tolerance)
    counts, edges = np.histogram(np.clip(values, -span, span), bins=bins, range=(-span, span))
    top = max(int(counts.max()), 1)

    def sx(v: float) -> float:
        return m + (w - 2 * m) * (v + span) / (2 * span)

    bars = "".join(
        f'<rect x="{sx(edges[i]):.1f}" y="{h - m - (h - 2 * m) * c / top:.1f}" width="{max(sx(edges[i + 1]) - sx(edges[i]) - 0.5, 0.5):.1f}" '
        f'height="{(h - 2 * m) * c / top:.1f}" fill="#3b6ea5"/>'
        for i, c in enumerate(counts)
    )
    band = f'<rect x="{sx(-tolerance):.1f}" y="{m}" width="{sx(tolerance) - sx(-tolerance):.1f}" height="{h - 2 * m}" fill="#1b7f3b" opacity="0.15"/>'
    ticks = "".join(
        f'<text x="{sx(t):.1f}" y="{h - m + 16}" text-anchor="middle">{t:+.2f}</text>'
        for t in np.linspace(-span, span, 5)
    )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="11">'
        f"{band}{bars}{ticks}"
        f'<line x1="{m}" y1="{h - m}" x2="{w - m}" y2="{h - m}" stroke="#444"/>'
        f'<text x="{w / 2}" y="{h - 8}" text-anchor="middle">{label}</text>'
        f'<text x="{m}" y="{m - 8}">points (max bin {top})</text></svg>'
    )


def _round_top(value: float) -> float:
    """The smallest 1, 2 or 5 times a power of ten at or above ``value``: an axis end that reads well."""
    exponent = math.floor(math.log10(value))
    for step in (1.0, 2.0, 5.0, 10.0):
        if step * 10.0**exponent >= value * (1 - 1e-12):
            return step * 10.0**exponent
    return 10.0 ** (exponent + 1)


def scatter_svg(x: np.ndarray, y: np.ndarray, xlabel: str, ylabel: str, title: str) -> str:
    """A linear scatter plot of predicted (x) against actual (y), each axis scaled to its own data.

    The y = x line is drawn where it falls inside the frame: the two axes differ when the predicted
    uncertainty and the actual error are of different sizes, and a shared scale would squash one.
    """
    w, h, m = 460, 300, 50
    finite = np.isfinite(x) & np.isfinite(y)
    x, y = x[finite], y[finite]
    if not len(x):
        return "<p>No predicted uncertainty: this merge method does not estimate one.</p>"
    x_top = _round_top(float(max(np.percentile(x, 99.5), 1e-6)))
    y_top = _round_top(float(max(np.percentile(y, 99.5), 1e-6)))

    def sx(v: float) -> float:
        return m + (w - 2 * m) * min(v, x_top) / x_top

    def sy(v: float) -> float:
        return h - m - (h - 2 * m) * min(v, y_top) / y_top

    dots = "".join(
        f'<circle cx="{sx(a):.1f}" cy="{sy(b):.1f}" r="1.5" fill="#3b6ea5" opacity="0.5"/>'
        for a, b in zip(x, y, strict=True)
    )
    end = min(x_top, y_top)
    ticks = "".join(
        f'<text x="{sx(t):.1f}" y="{h - m + 14}" text-anchor="middle">{t:g}</text>'
        for t in np.linspace(0, x_top, 5)
    ) + "".join(
        f'<text x="{m - 4}" y="{sy(t) + 4:.1f}" text-anchor="end">{t:g}</text>'
        for t in np.linspace(0, y_top, 5)
    )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="11">'
        f'<text x="{w / 2}" y="16" text-anchor="middle" font-size="13">{title}</text>'
        f'<rect x="{m}" y="{m}" width="{w - 2 * m}" height="{h - 2 * m}" fill="none" stroke="#444"/>{dots}'
        f'<line x1="{sx(0)}" y1="{sy(0)}" x2="{sx(end):.1f}" y2="{sy(end):.1f}" stroke="#c33" stroke-dasharray="5,4"/>'
        f"{ticks}"
        f'<text x="{w / 2}" y="{h - 10}" text-anchor="middle">{xlabel}</text>'
        f'<text x="12" y="{h / 2}" transform="rotate(-90 12 {h / 2})" text-anchor="middle">{ylabel}</text>'
        f'<text x="{w - m}" y="{m - 6}" text-anchor="end" fill="#c33">dashed: actual = predicted</text></svg>'
    )


def section_svg(nominal: np.ndarray, measured: np.ndarray, deviation: np.ndarray, limit: float) -> str:
    """A cross-section: nominal segments (K, 2, 2) in black, measured points (M, 2) coloured by deviation.

    Coordinates and deviations in mm; equal scales on both axes, with a round scale bar.
    """
    w, h, m = 900, 380, 24
    everything = np.concatenate([nominal.reshape(-1, 2), measured.reshape(-1, 2)])
    if not len(everything):
        return "<p>The plane misses the reference and the cloud.</p>"
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    size = max(float((hi - lo)[0]) / (w - 2 * m), float((hi - lo)[1]) / (h - 2 * m), 1e-9)

    def px(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return m + (p[..., 0] - lo[0]) / size, h - m - (p[..., 1] - lo[1]) / size

    (ax, ay), (bx, by) = px(nominal[:, 0]), px(nominal[:, 1])
    lines = "".join(
        f'<line x1="{a:.1f}" y1="{b:.1f}" x2="{c:.1f}" y2="{d:.1f}" stroke="#111" stroke-width="1.2"/>'
        for a, b, c, d in zip(ax, ay, bx, by, strict=True)
    )
    mx, my = px(measured)
    rgb = colours(deviation / 1e3, limit / 1e3) if len(deviation) else np.zeros((0, 3))
    dots = "".join(
        f'<circle cx="{a:.1f}" cy="{b:.1f}" r="1.6" fill="{_rgb(c)}" stroke="#555" stroke-width="0.3"/>'
        for a, b, c in zip(mx, my, rgb, strict=True)
    )
    bar = 10.0 ** math.floor(math.log10(max(float(np.max(hi - lo)), 1e-6) / 2))
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h + 20}" font-family="sans-serif" font-size="11">'
        f'<rect width="{w}" height="{h}" fill="#f4f4f4"/>{lines}{dots}'
        f'<line x1="{m}" y1="{h + 8}" x2="{m + bar / size:.1f}" y2="{h + 8}" stroke="#222" stroke-width="3"/>'
        f'<text x="{m + bar / size + 6:.1f}" y="{h + 12}">{bar:g} mm (the plane\'s right and up; up is the base z)</text></svg>'
    )


def views_svg(points: np.ndarray, rgb: np.ndarray, limit: int = 6000) -> str:
    """Top, front and side projections of the coloured points (robot base axes, mm scale bar)."""
    if not len(points):
        return "<p>no data</p>"
    pick = np.random.default_rng(2).choice(len(points), size=min(limit, len(points)), replace=False)
    p, c = points[pick], rgb[pick]
    panels = []
    for name, (a, b) in (
        ("top (x right, y up)", (0, 1)),
        ("front (x right, z up)", (0, 2)),
        ("side (y right, z up)", (1, 2)),
    ):
        u, v = p[:, a], p[:, b]
        size = max(float(u.max() - u.min()), float(v.max() - v.min()), 1e-6)
        s, w = 260, 280

        def px(val: np.ndarray, lo: float, size: float = size, s: int = s) -> np.ndarray:
            return 10 + (val - lo) / size * s

        order = np.argsort(p[:, 3 - a - b])  # draw far points first
        dots = "".join(
            f'<rect x="{x:.1f}" y="{w - y:.1f}" width="2" height="2" fill="{_rgb(col)}"/>'
            for x, y, col in zip(
                px(u[order], float(u.min())), px(v[order], float(v.min())), c[order], strict=True
            )
        )
        bar = 10.0 ** math.floor(math.log10(size * 1e3 / 2))  # a round scale bar in mm
        panels.append(
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{w + 30}" font-family="sans-serif" font-size="11">'
            f'<rect width="{w}" height="{w}" fill="#20242a"/>{dots}'
            f'<line x1="10" y1="{w + 12}" x2="{10 + bar / 1e3 / size * s:.1f}" y2="{w + 12}" stroke="#222" stroke-width="3"/>'
            f'<text x="14" y="{w + 26}">{bar:g} mm — {name}</text></svg>'
        )
    return "".join(panels)


def colours(deviation: np.ndarray, limit_m: float) -> np.ndarray:
    """A diverging blue-white-red colour map of signed deviations over [-limit, +limit], uint8 RGB."""
    t = np.clip(deviation / limit_m, -1.0, 1.0)
    white = np.array([255.0, 255.0, 255.0])
    blue, red = np.array([33.0, 102.0, 172.0]), np.array([178.0, 24.0, 43.0])
    out = np.where(t[:, None] < 0, white + (blue - white) * -t[:, None], white + (red - white) * t[:, None])
    return np.asarray(np.rint(out), dtype=np.uint8)
