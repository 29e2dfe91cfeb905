"""``cellscan calibrate``: flange_T_camera from a recording of a plane into WS/calibrate/."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cellscan.pipeline.cli.options import (
    config_option,
    echo,
    force_option,
    library_errors,
    print_result,
    progress_bar,
    workspace_option,
)
from cellscan.pipeline.cli.types import TRANSFORM, FloatVector
from cellscan.pipeline.errors import ConfigError

if TYPE_CHECKING:
    from cellscan.pipeline.runner import StageRun


def _auto_or_off(name: str, default: str, text: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """An ``auto|off`` option: estimate a quantity when the poses make it observable, or never."""
    return click.option(
        name, type=click.Choice(["auto", "off"]), default=default, show_default=True, help=text
    )


def parse_plane(text: str) -> float | None:
    """``auto`` -> None (found), ``z=0.30`` -> 0.30 (a known plane z = 0.30 m in the base frame).

    Raises:
        ConfigError: Anything else.
    """
    if text.strip().lower() == "auto":
        return None
    key, _, value = text.replace(" ", "").partition("=")
    try:
        if key.lower() != "z":
            raise ValueError(key)
        return float(value)
    except ValueError as exc:
        raise ConfigError(f"--plane: {text!r}; expected auto or z=HEIGHT in metres, such as z=0.30") from exc


def calibrate_settings(config: Path | None, opts: dict[str, Any]) -> Any:
    """Calibrate settings from the cell configuration and the command line."""
    from cellscan.pipeline.cli.ingest import settings_from
    from cellscan.pipeline.config import load_config
    from cellscan.stages.calibrate import CalibrateSettings

    settings = CalibrateSettings(ingest=settings_from(load_config(config)))
    if opts.get("initial"):
        settings = dataclasses.replace(settings, initial=tuple(opts["initial"]))
    solve = dataclasses.replace(
        settings.solve,
        depth_scale=opts.get("depth_scale") or "auto",
        time_offset=opts.get("time_offset") or "auto",
        joint_offsets=opts.get("joint_offsets") or "off",
    )
    return dataclasses.replace(settings, plane_z_m=parse_plane(opts.get("plane") or "auto"), solve=solve)


def print_calibrate(run: StageRun, ws: Path) -> None:
    """Print what a calibrate run found (or which calibration it reused)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    c = run.manifest["counts"]
    folder = ws / "calibrate"
    if "imported_from" in c:
        print_result(run, f"hand-eye reused from {c['imported_from']}", folder)
        return
    matrix = np.asarray(c["flange_T_camera"]).reshape(4, 4)
    x, y, z = matrix[:3, 3]
    roll, pitch, yaw = Rotation.from_matrix(matrix[:3, :3]).as_euler("xyz")
    b = c["bound95"]
    t95 = max(b[k] for k in ("tx", "ty", "tz")) * 1e3
    r95 = np.degrees(max(b[k] for k in ("rx", "ry", "rz")))
    more = [
        f"flange_T_camera: {x:.5f},{y:.5f},{z:.5f},{roll:.6f},{pitch:.6f},{yaw:.6f} "
        f"(95 % within {t95:.3f} mm and {r95:.4f} deg per axis)"
    ]
    values = c["values"]
    if "depth_scale" in values:
        more.append(f"depth scale: {1 + values['depth_scale']:.5f} (95 % +-{b['depth_scale']:.5f})")
    if "time_offset" in values:
        more.append(
            f"time offset: {values['time_offset'] * 1e3:.2f} ms (95 % +-{b['time_offset'] * 1e3:.2f} ms)"
        )
    more.append(f"report: {folder / 'calibration.html'}")
    wrote = (
        f"{c['views']} views ({c['stops']} stops), mean distance to the plane "
        f"{c['objectives_mm']['initial']:.3f} -> {c['objectives_mm']['stage3']:.3f} mm, "
        f"{run.manifest['seconds']:.1f} s"
    )
    print_result(run, wrote, folder, *more)


def suggest(ws: Path, config: Path | None, opts: dict[str, Any]) -> None:
    """Write the fewest-stops calibration trajectory to WS/calibrate/suggested_trajectory.parquet."""
    import numpy as np

    from cellscan.recordings.models.robot import RobotModel
    from cellscan.recordings.sim import scripted
    from cellscan.recordings.sim.scan import d415_intrinsics
    from cellscan.stages.calibrate.suggest import suggest_trajectory

    hand_eye = (
        np.asarray(opts["initial"]).reshape(4, 4) if opts.get("initial") else scripted.DEFAULT_FLANGE_T_CAMERA
    )
    z = parse_plane(opts.get("plane") or "auto") or 0.0
    x, y = opts.get("centre") or (1.1, 0.0)
    stops, trajectory = suggest_trajectory(
        RobotModel.builtin(), d415_intrinsics(848, 480), hand_eye, z, (x, y)
    )
    folder = ws / "calibrate"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "suggested_trajectory.parquet"
    trajectory.write(path)  # type: ignore[attr-defined]
    echo(f"suggest: {len(stops)} stops make every direction observable:")
    for stop in stops:
        echo(f"  {stop.describe()}")
    echo(f"trajectory: {path} (cellscan capture -o REC --trajectory {path})")


@click.command("calibrate")
@click.argument("recording", required=False, type=click.Path(exists=True, path_type=Path))
@workspace_option
@config_option
@click.option(
    "--initial",
    type=TRANSFORM,
    help="Initial flange_T_camera 'x,y,z,roll,pitch,yaw' (m, rad); default /tf_static.",
)
@click.option(
    "--plane", default="auto", show_default=True, help="auto (found) or z=HEIGHT (known, base frame, m)."
)
@_auto_or_off("--depth-scale", "auto", "Estimate the depth scale when observable.")
@_auto_or_off("--time-offset", "auto", "Estimate the camera-to-robot time offset when observable.")
@_auto_or_off("--joint-offsets", "off", "Estimate the observable joint zero offsets.")
@click.option(
    "--suggest", is_flag=True, help="Write a calibration trajectory that makes every direction observable."
)
@click.option(
    "--centre",
    type=FloatVector(2, "m"),
    help="With --suggest: 'x,y' (m, base frame) of the point the stops look at (default 1.1,0).",
)
@force_option
@library_errors
def calibrate_command(
    recording: Path | None, ws: Path, config: Path | None, force: bool, **opts: Any
) -> None:
    """Calibrate flange_T_camera from RECORDING (a plane seen from many poses) into WS/calibrate/.

    Writes hand_eye.parquet (the transform, its covariance, the plane, depth scale, time offset,
    observability), residuals.parquet and calibration.html. Refuses, and says which stops to add, when
    the poses leave a direction undetermined. Merge then uses it in this workspace.

    \b
    Examples:
      cellscan calibrate calib.mcap -o ws
      cellscan calibrate calib.mcap -o ws --initial 0.035,0,0.06,0,0,-1.5708 --plane z=0
      cellscan calibrate --suggest -o ws
    """
    from cellscan.pipeline.runner import run_stage

    if opts["suggest"]:
        suggest(ws, config, opts)
        return
    if recording is None:
        raise click.UsageError("RECORDING is required (or --suggest)")
    settings = calibrate_settings(config, opts)
    with progress_bar("calibrate") as progress:
        run = run_stage(ws, "calibrate", settings, {"calibration": recording}, force=force, progress=progress)
    print_calibrate(run, ws)
