"""Capture through the replay drivers: a recording played back and re-recorded is the same recording."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from factory import DEPTH_TOPIC, write_scan

from cellscan.recordings.drivers.capture import STATS_TOPIC, CaptureSettings, capture
from cellscan.recordings.drivers.replay import ReplayCamera, ReplayClock, ReplayRobot
from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.writer import RecordingWriter
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory
from cellscan.stages.ingest import IngestSettings, ingest

IDLE = JointTrajectory(RobotModel.builtin().joint_names, np.array([0.0, 1.0]), np.zeros((2, 6)))


def replay_capture(
    source: Path, out: Path, *, pace: str = "fast", queue: int = 64, drop: bool = False
) -> dict[str, int]:
    clock = ReplayClock(pace)  # type: ignore[arg-type]
    camera, robot = ReplayCamera(source, clock), ReplayRobot(source, clock)
    settings = CaptureSettings(queue_size=queue, drop_when_full=drop)
    with RecordingWriter(out, "ros2-mcap") as writer, camera, robot:
        stats = capture(camera, robot, IDLE, writer, RobotModel.builtin(), settings)
    return vars(stats)


def test_replay_camera_yields_the_recorded_frames_and_stamps(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "scan.mcap", "mcap-ros2", n_frames=6)
    with ReplayCamera(truth.path, ReplayClock("fast")) as camera:
        frames = list(camera.frames())  # type: ignore[attr-defined]
    assert [f.stamp_ns for f in frames] == truth.frame_stamps_ns
    assert [f.sequence for f in frames] == list(range(6))
    for frame, expected in zip(frames, truth.frames, strict=True):
        np.testing.assert_array_equal(frame.depth, expected)


def test_replay_robot_yields_the_recorded_joint_states(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "scan.mcap", "mcap-ros2")
    robot = ReplayRobot(truth.path, ReplayClock("fast"))
    with robot:
        robot.execute(IDLE)
        samples = list(robot.joint_states())
    assert robot.joint_names == truth.joint_names
    assert [s.stamp_ns for s in samples] == truth.joint_stamps_ns
    np.testing.assert_array_equal(np.array([s.positions for s in samples]), truth.joint_positions)


def test_recorded_pace_takes_the_recorded_time(tmp_path: Path) -> None:
    import time

    truth = write_scan(tmp_path / "scan.mcap", "mcap-ros2", n_frames=7, fps=30.0)
    with ReplayCamera(truth.path, ReplayClock("recorded")) as camera:
        t0 = time.monotonic()
        list(camera.frames())  # type: ignore[attr-defined]
        elapsed = time.monotonic() - t0
    assert elapsed >= 6 / 30 - 0.01


def test_capture_of_a_replay_reproduces_the_recording(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "scan.mcap", "mcap-ros2", n_frames=8)
    stats = replay_capture(truth.path, tmp_path / "copy")
    assert stats["frames_written"] == 8 and stats["frames_dropped"] == 0 and stats["device_gaps"] == 0
    assert stats["joint_samples"] == len(truth.joint_stamps_ns)
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    ingest(truth.path, IngestSettings(), a)
    ingest(tmp_path / "copy", IngestSettings(flange_T_camera=tuple(truth.flange_T_camera.ravel())), b)
    for name in ("frames", "joints"):
        ta, tb = pq.read_table(a / f"{name}.parquet"), pq.read_table(b / f"{name}.parquet")
        assert ta.drop_columns(["log_time_ns"] if name == "frames" else []).equals(
            tb.drop_columns(["log_time_ns"] if name == "frames" else [])
        )
    np.testing.assert_allclose(
        np.array(pq.read_table(a / "poses.parquet").column("base_T_camera").to_pylist()),
        np.array(pq.read_table(b / "poses.parquet").column("base_T_camera").to_pylist()),
        atol=1e-12,
    )
    with open_recording(tmp_path / "copy") as rec:
        written = [json.loads(m.msg.data) for m in rec.messages([STATS_TOPIC])]
        assert written[0]["frames_written"] == 8
        assert rec.topics["/robot_description"].count == 1


@pytest.mark.parametrize("queue", [1, 2])
def test_dropped_frames_are_counted_never_lost_silently(tmp_path: Path, queue: int) -> None:
    truth = write_scan(
        tmp_path / "scan.mcap", "mcap-ros2", n_frames=30, width=64, height=48, joint_rate=1000.0
    )
    stats = replay_capture(truth.path, tmp_path / "copy", queue=queue, drop=True)
    assert stats["frames_received"] == 30
    assert stats["frames_written"] + stats["frames_dropped"] == 30
    assert stats["frames_written"] >= 1 and stats["max_queue"] <= queue
    with open_recording(tmp_path / "copy") as rec:
        assert rec.count([DEPTH_TOPIC])[DEPTH_TOPIC] == stats["frames_written"]
        assert (
            json.loads(next(iter(rec.messages([STATS_TOPIC]))).msg.data)["frames_dropped"]
            == stats["frames_dropped"]
        )
