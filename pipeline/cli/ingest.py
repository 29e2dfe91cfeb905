"""``cellscan ingest``: a recording into WS/ingest/."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cellscan.pipeline.cli.options import (
    config_option,
    force_option,
    library_errors,
    print_result,
    progress_bar,
    recording_argument,
    workspace_option,
)
from cellscan.pipeline.cli.types import CLOCK_OFFSET_S, POSITIVE_M, TRANSFORM

if TYPE_CHECKING:
    from cellscan.pipeline.config import CellConfig
    from cellscan.pipeline.runner import StageRun
    from cellscan.stages.ingest import IngestSettings


def settings_from(config: CellConfig, **cli: Any) -> IngestSettings:
    """Merge the cell configuration with command-line values (the command line wins)."""
    from cellscan.recordings.formats.topics import TopicOverrides

    base = config.ingest
    topics = TopicOverrides(
        depth=cli.get("depth_topic") or base.topics.depth,
        camera_info=cli.get("camera_info_topic") or base.topics.camera_info,
        joint_states=cli.get("joint_topic") or base.topics.joint_states,
    )
    given = {
        "depth_scale": cli.get("depth_scale"),
        "time_offset_s": cli.get("time_offset"),
        "urdf": cli.get("urdf"),
        "base_frame": cli.get("base_frame"),
        "flange_frame": cli.get("flange_frame"),
        "flange_T_camera": cli.get("flange_T_camera"),
        "poses": cli.get("poses"),
        "camera_frame": cli.get("camera_frame"),
    }
    return dataclasses.replace(base, topics=topics, **{k: v for k, v in given.items() if v is not None})


def print_ingest(run: StageRun, ws: Path) -> None:
    """Print what an ingest run wrote, with its warnings and notes."""
    c = run.manifest["counts"]
    wrote = (
        f"{c['frames']} frames {c['width']}x{c['height']} (depth scale {c['depth_scale']:.6g} m from "
        f"{c['depth_scale_source']}), {c['joint_samples']} joint samples, {c['poses']} poses, "
        f"{run.manifest['seconds']:.1f} s"
    )
    print_result(run, wrote, ws / run.stage)


@click.command("ingest")
@recording_argument
@workspace_option
@config_option
@click.option("--depth-topic", help="Depth image topic (default: found by type and name).")
@click.option("--camera-info-topic", help="CameraInfo topic of the depth stream.")
@click.option("--joint-topic", help="JointState topic (default: /joint_states).")
@click.option("--depth-scale", type=POSITIVE_M, help="Metres per depth unit (default: from the recording).")
@click.option("--time-offset", type=CLOCK_OFFSET_S, help="Seconds added to camera stamps to get robot time.")
@click.option("--urdf", type=click.Path(exists=True, dir_okay=False, path_type=Path), help="Robot URDF.")
@click.option("--base-frame", help="Robot base frame, the /tf chain's base end (default base_link).")
@click.option("--flange-frame", help="Robot flange frame (default tool0).")
@click.option(
    "--flange-T-camera",
    "flange_T_camera",
    type=TRANSFORM,
    help="Hand-eye to the depth optical frame: 'x,y,z,roll,pitch,yaw' or 'x,y,z,qx,qy,qz,qw' (m, rad).",
)
@click.option(
    "--poses",
    type=click.Choice(["auto", "joints", "tf"]),
    help="Poses from the joint states or the /tf and /tf_static chain (default auto: joints, else /tf).",
)
@click.option("--camera-frame", help="Camera end of the /tf chain (default: camera_info's frame_id).")
@force_option
@library_errors
def ingest_command(recording: Path, ws: Path, config: Path | None, force: bool, **cli: Any) -> None:
    """Read RECORDING into WS/ingest/: frames, camera, joints and poses.

    RECORDING is a ROS 1 bag, a ROS 2 bag folder (MCAP or sqlite3), an MCAP file or a realsense-viewer
    .bag. Topics are found by type and name; flange poses come from the joint states through the robot
    model (--urdf, else /robot_description, else the built-in ABB IRB 2600-12/1.65), or, without joint
    states or with --poses tf, from the recorded /tf and /tf_static chain.

    \b
    Example:
      cellscan ingest scan.mcap -o ws
      cellscan ingest scan_bag/ -o ws --flange-T-camera 0.05,0,0.08,0,-1.5708,0
    """
    from cellscan.pipeline.config import load_config
    from cellscan.pipeline.runner import run_stage

    settings = settings_from(load_config(config), **cli)
    with progress_bar("ingest") as progress:
        run = run_stage(ws, "ingest", settings, {"recording": recording}, force=force, progress=progress)
    print_ingest(run, ws)
