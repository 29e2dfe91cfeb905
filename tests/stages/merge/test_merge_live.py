"""Streaming merge: frames posed live from joint states, and ``cellscan merge --follow``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from factory import DATA

from cellscan.pipeline.cli import cli
from cellscan.recordings.drivers.base import DepthFrame, JointSample
from cellscan.recordings.geometry.ply import read_ply
from cellscan.recordings.models.robot import RobotModel
from cellscan.stages.merge.live import LivePoser

ROBOT = RobotModel.builtin()


def poser() -> LivePoser:
    return LivePoser(ROBOT, ROBOT.joint_names, np.eye(4))


def joints(t_ns: int, value: float) -> JointSample:
    return JointSample(t_ns, np.full(6, value))


def frame(t_ns: int) -> DepthFrame:
    return DepthFrame(t_ns, np.zeros((2, 2), np.uint16), 0)


def test_frames_wait_for_joint_data_and_are_interpolated() -> None:
    p = poser()
    assert p.joint(joints(0, 0.0)) == []
    assert p.frame(frame(500)) == []  # not yet covered
    ready = p.joint(joints(1000, 0.2))
    assert len(ready) == 1
    np.testing.assert_allclose(ready[0][1], ROBOT.fk(np.full(6, 0.1)), atol=1e-12)


def test_frames_before_the_joint_data_are_counted_not_extrapolated() -> None:
    p = poser()
    p.joint(joints(1000, 0.0))
    assert p.frame(frame(500)) == []
    p.joint(joints(2000, 0.0))
    assert p.counts["before_joint_data"] == 1 and p.counts["posed"] == 0
    p.frame(frame(5000))
    p.finish()
    assert p.counts["after_joint_data"] == 1


def test_joint_history_stays_bounded() -> None:
    p = poser()
    for i in range(5000):
        p.joint(joints(i * 4_000_000, 0.0))  # 250 Hz for 20 s
        if i % 8 == 0:
            p.frame(frame(i * 4_000_000))
    assert len(p.joints) <= 2 * 250 + 10


def test_a_stalled_robot_stream_is_an_error() -> None:
    p = poser()
    with pytest.raises(Exception, match="frames wait for joint states; the robot stream has stalled"):
        for i in range(100):
            p.frame(frame(i))


def test_follow_gives_the_offline_cloud(tmp_path: Path) -> None:
    rec = DATA / "sim_part_a.mcap"
    offline, live = tmp_path / "offline", tmp_path / "live"
    assert CliRunner().invoke(cli, ["ingest", str(rec), "-o", str(offline)]).exit_code == 0
    assert CliRunner().invoke(cli, ["merge", "-o", str(offline)]).exit_code == 0
    result = CliRunner().invoke(cli, ["merge", "--follow", str(rec), "--pace", "fast", "-o", str(live)])
    assert result.exit_code == 0, result.output
    a, b = read_ply(offline / "merge" / "cloud.ply"), read_ply(live / "merge" / "cloud.ply")
    # Same frames, same poses (exact joint samples at frame stamps), same rounds: the same cloud.
    np.testing.assert_allclose(
        np.column_stack([b["x"], b["y"], b["z"]]), np.column_stack([a["x"], a["y"], a["z"]]), atol=1e-9
    )
    manifest = json.loads((live / "merge" / "manifest.json").read_text())
    assert manifest["stage"] == "merge-follow" and manifest["parameters"]["follow"] is True
    assert manifest["counts"]["posed"] == 6
