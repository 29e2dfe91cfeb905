"""``cellscan demo``: simulate a scan and run the whole pipeline on it."""

from __future__ import annotations

from pathlib import Path

import click

from cellscan.pipeline.cli.options import echo, library_errors, workspace_option
from cellscan.pipeline.demo import run_demo
from cellscan.recordings.synthetic import PlaneScanSpec


@click.command()
@workspace_option
@click.option("--frames", default=60, show_default=True, help="Depth frames to simulate (30 fps).")
@click.option("--width", default=424, show_default=True, help="Depth image width (height follows 16:9-ish).")
@click.option("--seed", default=0, show_default=True, help="Noise seed.")
@library_errors
def demo(ws: Path, frames: int, width: int, seed: int) -> None:
    """Simulate a scan of the table plane, run every stage on it, and check against the truth.

    \b
    Example:
      cellscan demo -o demo-ws
    """
    spec = PlaneScanSpec(frames=frames, width=width, height=round(width * 480 / 848), seed=seed)
    result = run_demo(ws, spec)
    c = result.ingest.manifest["counts"]
    echo(f"simulated: {result.recording} ({frames} frames {spec.width}x{spec.height}, D415 noise model)")
    echo(
        f"ingest:    {c['frames']} frames, {c['joint_samples']} joint samples, {c['poses']} poses "
        f"-> {ws / 'ingest'}"
    )
    echo(f"check:     camera poses match the simulator's within {result.pose_error_m:.1e} m")
    echo(
        f"check:     {result.points} back-projected points lie on the true table plane: "
        f"mean {result.plane_mean_mm:+.3f} mm, rms {result.plane_rms_mm:.3f} mm (sensor noise, unmerged)"
    )
