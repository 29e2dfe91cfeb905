"""``cellscan capture``: drive a camera and a robot together and record a scan."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import click

from cellscan.pipeline.cli.options import echo, library_errors, progress_bar, result_line, warn
from cellscan.pipeline.cli.types import CLOCK_OFFSET_S, COUNT, RESOLUTION, TRANSFORM, FloatVector, Number
from cellscan.recordings.formats.choices import FORMATS, Format
from cellscan.recordings.sim.choices import KINDS, PACES, PRESETS, SCENES

if TYPE_CHECKING:
    from cellscan.recordings.drivers.base import CameraDriver, RobotDriver
    from cellscan.recordings.drivers.capture import CaptureStats
    from cellscan.recordings.models.trajectory import JointTrajectory

Source = Literal["sim", "replay", "realsense", "abb"]


def _report(stats: CaptureStats, out: Path) -> None:
    if stats.frames_dropped:
        warn(f"{stats.frames_dropped} frames dropped: the writer fell behind the camera")
    result_line(
        "capture",
        f"{stats.frames_written} frames, {stats.joint_samples} joint samples, "
        f"{stats.frames_dropped} dropped, {stats.device_gaps} device gaps, {stats.seconds:.1f} s",
        out,
    )


def _sim(out: Path, fmt: Format, trajectory: JointTrajectory | None, opts: dict[str, Any]) -> None:
    import numpy as np

    from cellscan.recordings.sim.cell import KinematicErrors
    from cellscan.recordings.sim.depth_camera import DepthNoiseModel
    from cellscan.recordings.sim.scan import SimScanSpec, simulate_capture

    width, height = opts["resolution"]
    noise = DepthNoiseModel.preset(opts["noise"])
    errors = KinematicErrors(
        joint_offsets_rad=opts["joint_offsets"] or (0.0,) * 6,
        link_length_errors_m=opts["link_errors"] or (0.0,) * 6,
        time_offset_s=opts["time_offset"],
    )
    spec = SimScanSpec(
        scene=opts["scene"],
        kind=opts["kind"],
        width=width,
        height=height,
        fps=opts["fps"],
        noise=noise,
        errors=errors,
        seed=opts["seed"],
        pace=opts["pace"],
        defect=opts["defect"],
    )
    if opts["hand_eye"]:
        hand_eye = np.array(opts["hand_eye"]).reshape(4, 4)
        spec = dataclasses.replace(spec, flange_T_camera=hand_eye)
    with progress_bar("capture") as progress:
        stats, truth = simulate_capture(
            out,
            spec,
            fmt,
            trajectory=trajectory,
            max_frames=opts["max_frames"],
            on_frame=lambda s: progress(s.frames_written, s.frames_written),
        )
    _report(stats, out)
    result_line("truth", "the simulator's ground truth", truth)


def _real_drivers(camera: Source, robot: Source, opts: dict[str, Any]) -> tuple[CameraDriver, RobotDriver]:
    from cellscan.pipeline.errors import ConfigError

    if camera == "replay" and robot == "replay":
        from cellscan.recordings.drivers.replay import ReplayCamera, ReplayClock, ReplayRobot

        if opts["replay"] is None:
            raise ConfigError("--camera replay needs --replay RECORDING")
        clock = ReplayClock("fast" if opts["pace"] == "fast" else "recorded")
        return ReplayCamera(opts["replay"], clock), ReplayRobot(opts["replay"], clock)
    if camera == "realsense" and robot == "abb":
        from cellscan.recordings.drivers.abb import AbbRobot
        from cellscan.recordings.drivers.realsense import RealSenseCamera, RealSenseConfig

        width, height = opts["resolution"]
        arm_config = _abb_config(opts)
        cam = RealSenseCamera(RealSenseConfig(width=width, height=height, fps=int(opts["fps"])))
        return cam, AbbRobot(arm_config)
    raise ConfigError(
        f"--camera {camera} with --robot {robot}: "
        "expected sim with sim, replay with replay, or realsense with abb"
    )


def _abb_config(opts: dict[str, Any]) -> Any:
    from cellscan.pipeline.errors import ConfigError
    from cellscan.recordings.drivers.abb import AbbConfig

    if opts["robot_url"] is None:
        raise ConfigError("--robot abb needs --robot-url http://<address of the controller's WAN port>")
    return AbbConfig(rws_url=opts["robot_url"])


def _dry_run(camera: Source, robot: Source, opts: dict[str, Any]) -> None:
    from cellscan.recordings.drivers.check import check_cell

    cam, arm = _real_drivers(camera, robot, opts)
    for line in check_cell(cam, arm).lines:
        echo(line)  # a report of findings, not one result line


def _write_rapid(path: Path, trajectory: JointTrajectory | None, opts: dict[str, Any]) -> None:
    from cellscan.pipeline.errors import ConfigError
    from cellscan.recordings.drivers.abb_rapid import rapid_module

    if trajectory is None:
        raise ConfigError("--write-rapid needs --trajectory (its first waypoint is the start pose)")
    text = rapid_module(trajectory, _abb_config(opts))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    result_line("capture", "RAPID module", path)


def _hardware(
    out: Path,
    fmt: Format,
    trajectory: JointTrajectory | None,
    camera: Source,
    robot: Source,
    opts: dict[str, Any],
) -> None:
    import numpy as np

    from cellscan.pipeline.errors import ConfigError
    from cellscan.recordings.drivers.capture import CaptureSettings, capture
    from cellscan.recordings.formats.writer import RecordingWriter
    from cellscan.recordings.models.robot import RobotModel
    from cellscan.recordings.models.trajectory import JointTrajectory

    cam, arm = _real_drivers(camera, robot, opts)
    model = RobotModel.builtin()
    if trajectory is None:
        if camera != "replay":
            raise ConfigError("--trajectory is required with real drivers")
        trajectory = JointTrajectory(model.joint_names, np.array([0.0, 1.0]), np.zeros((2, 6)))
    hand_eye = np.array(opts["hand_eye"]).reshape(4, 4) if opts["hand_eye"] else None
    settings = CaptureSettings(
        queue_size=opts["queue"], drop_when_full=opts["pace"] != "fast", flange_T_camera=hand_eye
    )
    with RecordingWriter(out, fmt) as writer, cam, arm, progress_bar("capture") as progress:
        stats = capture(
            cam,
            arm,
            trajectory,
            writer,
            model,
            settings,
            lambda s: progress(s.frames_written, s.frames_written),
        )
    _report(stats, out)


@click.command("capture")
@click.option(
    "-o",
    "--output",
    "out",
    type=click.Path(path_type=Path),
    help="Recording to write (must not exist); not needed with --dry-run or --write-rapid.",
)
@click.option(
    "--camera",
    type=click.Choice(get_args(Source)[:3]),
    default="sim",
    show_default=True,
    help="Camera driver.",
)
@click.option(
    "--robot",
    type=click.Choice(["sim", "replay", "abb"]),
    default="sim",
    show_default=True,
    help="Robot driver.",
)
@click.option(
    "--trajectory",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Joint trajectory (Parquet: t_s + one column per joint); default: scripted for --scene.",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    default="ros2-mcap",
    show_default=True,
    help="Recording format.",
)
@click.option(
    "--scene", type=click.Choice(SCENES), default="part_a", show_default=True, help="Simulated scene."
)
@click.option(
    "--kind",
    type=click.Choice(KINDS),
    default="arc",
    show_default=True,
    help="Scripted trajectory.",
)
@click.option(
    "--resolution",
    type=RESOLUTION,
    default="848x480",
    show_default=True,
    help="Depth resolution (848x480 or 1280x720).",
)
@click.option(
    "--fps",
    type=Number(0.0, 1000.0, low_open=True, unit="Hz"),
    default=30.0,
    show_default=True,
    help="Camera frame rate.",
)
@click.option(
    "--noise",
    type=click.Choice(PRESETS),
    default="d415",
    show_default=True,
    help="Simulated depth noise preset.",
)
@click.option("--joint-offsets", type=FloatVector(6, "rad"), help="Simulated joint offsets, 6 numbers (rad).")
@click.option("--link-errors", type=FloatVector(6, "m"), help="Simulated link-length errors, 6 numbers (m).")
@click.option(
    "--time-offset",
    type=CLOCK_OFFSET_S,
    default=0.0,
    show_default=True,
    help="Simulated robot-minus-camera clock offset (s).",
)
@click.option(
    "--hand-eye",
    type=TRANSFORM,
    help="flange_T_camera: 'x,y,z,roll,pitch,yaw' (sim truth / written to /tf_static).",
)
@click.option(
    "--pace",
    type=click.Choice(PACES),
    default="fast",
    show_default=True,
    help="Sim/replay pacing.",
)
@click.option("--max-frames", type=COUNT, help="Stop the simulated scan after this many frames.")
@click.option(
    "--replay",
    type=click.Path(exists=True, path_type=Path),
    help="Recording played by --camera/--robot replay.",
)
@click.option("--robot-url", help="ABB controller's RWS address on its WAN port (needed with --robot abb).")
@click.option(
    "--dry-run",
    is_flag=True,
    help="Check the connected cell (devices, options, clocks, controller state) and exit; nothing moves.",
)
@click.option(
    "--write-rapid",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Write the RAPID EGM module for --trajectory and --robot-url's settings, and exit.",
)
@click.option(
    "--queue", type=COUNT, default=64, show_default=True, help="Frame queue size before frames are dropped."
)
@click.option("--seed", type=int, default=0, show_default=True, help="Simulation seed.")
@click.option(
    "--defect",
    type=FloatVector(5, "m"),
    help="Sim: a bump 'x,y,z,radius,height' (m, part frame) on the simulated part, not on its STL.",
)
@library_errors
def capture_command(
    out: Path | None, camera: Source, robot: Source, trajectory: Path | None, fmt: Format, **opts: Any
) -> None:
    """Record a scan: the robot executes a trajectory while the camera streams.

    Everything is written as it arrives (standard ROS types, /robot_description, the hand-eye in
    /tf_static, capture counts on /cellscan/capture). With --camera sim --robot sim the simulated cell
    renders the scene and writes its ground truth to OUTPUT.truth/.

    \b
    Examples:
      cellscan capture -o scan_a --scene part_a
      cellscan capture -o calib.mcap --format mcap-ros2 --scene table --kind calibration
      cellscan capture -o copy.bag --format ros1 --camera replay --robot replay --replay scan_a
      cellscan capture --camera realsense --robot abb --robot-url http://10.0.0.20 --dry-run
    """
    from cellscan.recordings.models.trajectory import JointTrajectory

    traj = JointTrajectory.read(trajectory) if trajectory else None
    if opts["write_rapid"] is not None:
        _write_rapid(opts["write_rapid"], traj, opts)
        return
    if opts["dry_run"]:
        _dry_run(camera, robot, opts)
        return
    if out is None:
        from cellscan.pipeline.errors import ConfigError

        raise ConfigError("-o/--output is required (the recording to write)")
    if camera == "sim" and robot == "sim":
        _sim(out, fmt, traj, opts)
    else:
        _hardware(out, fmt, traj, camera, robot, opts)
