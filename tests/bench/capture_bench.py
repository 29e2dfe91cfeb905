"""Simulator and capture benchmarks.

- Simulator: frames per second of the simulated D415 (open3d ray casting + the depth model) on part A
  along its scripted scan, at 848x480 and 1280x720.
- Capture: a 1280x720 recording replayed at the recorded pace (30 fps) through the driver interfaces
  into a new recording with the real-time drop policy; the frames dropped because the writer fell
  behind, and the writer's headroom (capture as fast as possible, in frames per second, over 30).

Run: ``make bench`` (or ``python -m tests.bench.capture_bench --out FILE``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .machine import machine_info

BENCH_DIR = Path(__file__).resolve().parents[2] / "bench" / "work"


def simulator_fps(width: int, height: int, frames: int) -> float:
    """Frames per second of SimulatedDepthCamera.capture on part A's scan poses."""
    from cellscan.recordings.models.robot import RobotModel
    from cellscan.recordings.sim import scripted
    from cellscan.recordings.sim.depth_camera import DepthNoiseModel, SimulatedDepthCamera
    from cellscan.recordings.sim.scan import SimScanSpec, d415_intrinsics, scene_mesh

    spec = SimScanSpec(width=width, height=height)
    robot = RobotModel.builtin()
    trajectory = scripted.scan_trajectory("part_a", robot=robot)
    q = trajectory.positions[np.linspace(0, len(trajectory.t_s) - 1, frames).astype(int)]
    poses = robot.fk(q) @ spec.flange_T_camera
    camera = SimulatedDepthCamera(
        [scene_mesh(spec)], d415_intrinsics(width, height), DepthNoiseModel.preset("d415")
    )
    camera.capture(poses[0])  # warm-up: ray cache, BVH
    t0 = time.perf_counter()
    for pose in poses:
        camera.capture(pose)
    return frames / (time.perf_counter() - t0)


def source_recording(frames: int) -> Path:
    """A 1280x720 simulated scan of part A (generated once)."""
    from cellscan.recordings.sim.scan import SimScanSpec, simulate_capture

    path = BENCH_DIR / f"part_a_1280x720_{frames}"
    if not (path / "metadata.yaml").exists():
        shutil.rmtree(path, ignore_errors=True)
        BENCH_DIR.mkdir(parents=True, exist_ok=True)
        simulate_capture(path, SimScanSpec(width=1280, height=720), max_frames=frames)
    return path


def replay_capture(source: Path, pace: str) -> dict[str, float]:
    """Re-record ``source`` through the replay drivers; return the capture counts."""
    from cellscan.recordings.drivers.capture import CaptureSettings, capture
    from cellscan.recordings.drivers.replay import ReplayCamera, ReplayClock, ReplayRobot
    from cellscan.recordings.formats.writer import RecordingWriter
    from cellscan.recordings.models.robot import RobotModel
    from cellscan.recordings.models.trajectory import JointTrajectory

    robot = RobotModel.builtin()
    idle = JointTrajectory(robot.joint_names, np.array([0.0, 1.0]), np.zeros((2, 6)))
    clock = ReplayClock(pace)  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as tmp:
        camera, arm = ReplayCamera(source, clock), ReplayRobot(source, clock)
        settings = CaptureSettings(drop_when_full=True)
        with RecordingWriter(Path(tmp) / "copy", "ros2-mcap") as writer, camera, arm:
            stats = capture(camera, arm, idle, writer, robot, settings)
    return {k: float(v) for k, v in vars(stats).items()}


def main() -> None:
    """Run the benchmarks and write the results file."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=300)
    args = parser.parse_args()
    sim = {f"{w}x{h}": round(simulator_fps(w, h, 60), 1) for w, h in ((848, 480), (1280, 720))}
    source = source_recording(args.frames)
    realtime = replay_capture(source, "recorded")
    fast = replay_capture(source, "fast")
    result = {
        "benchmark": "simulator fps; capture of 1280x720 at 30 fps (replayed at the recorded pace)",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "measured": machine_info(),
        "simulator_fps": sim,
        "capture_realtime_1280x720_30fps": {
            "frames": realtime["frames_received"],
            "frames_written": realtime["frames_written"],
            "frames_dropped": realtime["frames_dropped"],
            "max_queue": realtime["max_queue"],
            "seconds": realtime["seconds"],
        },
        "capture_fast_fps": round(fast["frames_written"] / fast["seconds"], 1),
        "capture_headroom_over_30fps": round(fast["frames_written"] / fast["seconds"] / 30.0, 2),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2), file=sys.stdout)


if __name__ == "__main__":
    main()
