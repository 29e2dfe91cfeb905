"""``cellscan report``: WS/merge/cloud.ply against the reference, into WS/report/."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cellscan.pipeline.cli.options import (
    config_option,
    force_option,
    library_errors,
    print_result,
    result_line,
    workspace_option,
)
from cellscan.pipeline.cli.types import BOX, TRANSFORM, Number

if TYPE_CHECKING:
    from cellscan.pipeline.runner import StageRun
    from cellscan.stages.report import ReportSettings

# base_T_part when neither the cell configuration nor --part-pose gives one (row-major 4x4)
IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)

reference_option = click.option(
    "--reference",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="CAD mesh (STL, OBJ, PLY with faces) or reference scan (PLY cloud, normals optional).",
)


def report_settings(config: Path | None, opts: dict[str, Any]) -> ReportSettings:
    """Report settings from the cell configuration and the command line (the command line wins)."""
    from cellscan.pipeline.config import load_config, transform_from_table
    from cellscan.stages.report import ReportSettings

    part = load_config(config).part
    pose: tuple[float, ...] = IDENTITY
    if "base_T_part" in part:
        pose = transform_from_table(part["base_T_part"], f"{config}: part.base_T_part")
    if opts.get("part_pose"):
        pose = opts["part_pose"]
    from cellscan.stages.report.inspection import read_check_points

    return ReportSettings(
        base_T_part=pose,
        tolerance_m=opts["tolerance"] / 1e3,
        max_distance_m=opts["max_distance"] / 1e3,
        best_fit=opts["best_fit"],
        keep_background=bool(opts.get("keep_background")),
        crop=(*opts["crop"][0], *opts["crop"][1]) if opts.get("crop") else None,
        check_points=read_check_points(opts["points"]) if opts.get("points") else (),
        sections=tuple(opts.get("section") or ()),
    )


def coverage_text(summary: dict[str, Any]) -> str:
    """Coverage of the visible surface (when the poses are known) and of the whole surface."""
    whole = f"{summary['coverage'] * 100:.1f} % of the whole surface"
    if summary.get("coverage_visible") is None:
        return f"coverage {whole}"
    return f"coverage {summary['coverage_visible'] * 100:.1f} % of the visible surface ({whole})"


def print_report(run: StageRun, ws: Path) -> None:
    """Print the report's headline, with its warnings."""
    summary = json.loads((ws / "report" / "summary.json").read_text())
    verdict = "PASS" if summary["pass"] else "FAIL"
    wrote = (
        f"{verdict} at ±{summary['tolerance_mm']:.3f} mm "
        f"({summary['within_tolerance'] * 100:.1f} % within); "
        f"mean {summary['mean_mm']:+.3f} mm, RMS {summary['rms_mm']:.3f} mm, p95 {summary['p95_mm']:.3f} mm, "
        f"max {summary['max_mm']:.3f} mm over {summary['points']} points ({summary['no_data']} no data, "
        f"{summary['background']['removed']} background), {coverage_text(summary)}"
    )
    more = []
    if "best_fit" in summary:
        fit = summary["best_fit"]
        more.append(
            f"best fit: mean {fit['mean_mm']:+.3f} mm, RMS {fit['rms_mm']:.3f} mm, max {fit['max_mm']:.3f} mm"
        )
    print_result(run, wrote, ws / "report", *more)


report_options = [
    click.option(
        "--part-pose",
        type=TRANSFORM,
        help="base_T_part: 'x,y,z,roll,pitch,yaw' or 'x,y,z,qx,qy,qz,qw' (m, rad).",
    ),
    click.option(
        "--tolerance",
        type=Number(0.0, low_open=True, unit="mm"),
        default=0.5,
        show_default=True,
        help="Tolerance band, ± mm.",
    ),
    click.option(
        "--max-distance",
        type=Number(0.0, low_open=True, unit="mm"),
        default=5.0,
        show_default=True,
        help="Points farther from the reference (mm) are no data.",
    ),
    click.option("--best-fit", is_flag=True, help="Also report the error after best-fit (ICP) alignment."),
    click.option(
        "--keep-background",
        is_flag=True,
        help="Compare every point: do not set the support plane and what lies outside the part's box apart.",
    ),
    click.option("--crop", type=BOX, help="Box (m, robot base): points outside are background."),
    click.option(
        "--points",
        type=click.Path(exists=True, dir_okay=False, path_type=Path),
        help="Check points: CSV rows name,x,y,z (m, the reference's frame), labelled with their deviation.",
    ),
    click.option(
        "--section",
        multiple=True,
        help="Cross-section plane, 'x=V' (y=, z=) or 'x,y,z,nx,ny,nz' (m, the reference's frame). Repeat it.",
    ),
]


def with_report_options(func: Any) -> Any:
    """Add the report options to a command."""
    for option in reversed(report_options):
        func = option(func)
    return func


@click.command("report")
@workspace_option
@reference_option
@click.option(
    "--compare",
    "compare_with",
    multiple=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Workspaces with a report to set side by side; the page goes to -o/compare.html. Repeat it.",
)
@config_option
@with_report_options
@force_option
@library_errors
def report_command(
    ws: Path,
    reference: Path | None,
    config: Path | None,
    force: bool,
    compare_with: tuple[Path, ...],
    **opts: Any,
) -> None:
    """Compare WS/merge/cloud.ply with the reference: WS/report/deviation.{parquet,ply}, summary.json.

    Deviation is point-to-triangle for a mesh (signed), and to a local least-squares plane of the 6
    nearest reference points for a reference cloud. Points beyond --max-distance are no data.

    \b
    Example:
      cellscan report -o ws --reference part_a.stl --part-pose 1.1,0,0,0,0,0 --tolerance 0.5
      cellscan report -o cmp --compare ws-cylinder --compare ws-tsdf --compare ws-b3
    """
    if compare_with and reference is not None:
        raise click.UsageError(
            "--reference and --compare exclude each other: --compare sets reports side by side"
        )
    if compare_with:
        from cellscan.reports.compare import compare

        page = compare(list(compare_with), ws)
        result_line("compare", f"{len(compare_with)} runs side by side", page)
        return
    if reference is None:
        raise click.UsageError("--reference is required (unless --compare is given)")
    from cellscan.pipeline.runner import run_stage

    run = run_stage(ws, "report", report_settings(config, opts), {"reference": reference}, force=force)
    print_report(run, ws)
