"""The comparison page: several report runs side by side on one colour scale and in one table.

The table follows the paper's Table 2: max and mean error per part and method, which is how the merge
stage's baselines are set beside the cylinder merge.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cellscan.reports.errors import CompareError
from cellscan.reports.figures import colour_bar_svg, colours, views_svg
from cellscan.reports.html import CSS


def _run(ws: Path) -> dict[str, Any]:
    summary_path = ws / "report" / "summary.json"
    if not summary_path.is_file():
        raise CompareError(f"{summary_path}: missing; run `cellscan report` into {ws} first")
    summary = json.loads(summary_path.read_text())
    merge = ws / "merge" / "manifest.json"
    method = json.loads(merge.read_text())["parameters"].get("method", "?") if merge.is_file() else "?"
    table = pq.read_table(
        ws / "report" / "deviation.parquet", columns=["x", "y", "z", "deviation_m", "no_data"]
    )
    keep = ~table.column("no_data").to_numpy(zero_copy_only=False)
    points = np.column_stack([table.column(c).to_numpy() for c in ("x", "y", "z")])[keep]
    return {
        "ws": ws,
        "part": Path(summary["reference"]["path"]).stem,
        "method": method,
        "summary": summary,
        "points": points,
        "deviation": table.column("deviation_m").to_numpy()[keep],
    }


def compare(workspaces: list[Path], out: Path) -> Path:
    """Write ``out/compare.html`` for the given workspaces (each with a report); return its path.

    Raises:
        CompareError: A workspace has no report.
    """
    runs = [_run(ws) for ws in workspaces]
    limit_m = max(2 * r["summary"]["tolerance_mm"] for r in runs) / 1e3  # one colour scale for all
    parts = sorted({r["part"] for r in runs})
    methods = list(dict.fromkeys(r["method"] for r in runs))
    cell = {(r["part"], r["method"]): r["summary"] for r in runs}
    head = "".join(f"<th>{html.escape(m)}</th>" for m in methods)
    pivot = []
    for label, key in (("max error (mm)", "max_mm"), ("mean |error| (mm)", "mean_abs_mm")):
        for part in parts:
            values = "".join(
                f"<td>{cell[(part, m)][key]:.3f}</td>" if (part, m) in cell else "<td>–</td>" for m in methods
            )
            pivot.append(f"<tr><th>{html.escape(label)}</th><th>{html.escape(part)}</th>{values}</tr>")
    rows = "".join(
        f"<tr><td>{html.escape(str(r['ws']))}</td><td>{html.escape(r['part'])}</td><td>{html.escape(r['method'])}</td>"
        f"<td>{r['summary']['points']}</td><td>{r['summary']['mean_mm']:+.3f}</td><td>{r['summary']['rms_mm']:.3f}</td>"
        f"<td>{r['summary']['p95_mm']:.3f}</td><td>{r['summary']['max_mm']:.3f}</td>"
        f"<td>{r['summary']['within_tolerance']:.1%}</td><td>{r['summary']['coverage']:.1%}</td>"
        f"<td>{'PASS' if r['summary']['pass'] else 'FAIL'}</td></tr>"
        for r in runs
    )
    views = "".join(
        f"<section class=wide><h2>{html.escape(r['part'])} — {html.escape(r['method'])} ({html.escape(str(r['ws']))})</h2>"
        f"{views_svg(r['points'], colours(r['deviation'], limit_m))}</section>"
        for r in runs
    )
    legend = colour_bar_svg(-limit_m * 1e3, limit_m * 1e3, "deviation (mm), the same scale for every run")
    page = (
        f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>cellscan comparison</title><style>{CSS}</style></head><body>"
        f'<header style="background:#2f4b6e"><h1>Comparison of {len(runs)} runs</h1><p>{", ".join(parts)}; methods: {", ".join(methods)}</p></header><main>'
        f"<section class=wide><h2>Max and mean error per part and method (the paper's Table 2)</h2>"
        f"<table><tr><th></th><th>part</th>{head}</tr>{''.join(pivot)}</table></section>"
        f"<section class=wide><h2>All runs</h2><table><tr><th>workspace</th><th>part</th><th>method</th><th>points</th>"
        f"<th>mean (mm)</th><th>RMS (mm)</th><th>p95 (mm)</th><th>max (mm)</th><th>within tolerance</th><th>coverage</th><th>verdict</th></tr>{rows}</table>"
        f"{legend}</section>{views}</main></body></html>\n"
    )
    out.mkdir(parents=True, exist_ok=True)
    path = out / "compare.html"
    tmp = path.with_name(".compare.html.tmp")
    tmp.write_text(page)
    tmp.replace(path)
    return path
