"""``cellscan inspect`` through click's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner
from factory import DEPTH_TOPIC, INFO_TOPIC, write_scan

from cellscan.pipeline.cli import cli


def test_inspect_table(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.bag", "ros1", compression="lz4").path
    result = CliRunner().invoke(cli, ["inspect", str(rec)])
    assert result.exit_code == 0, result.output
    assert "format:    ROS 1 bag" in result.output
    assert f"      5  sensor_msgs/msg/Image       {DEPTH_TOPIC}" in result.output
    assert f"  depth:             {DEPTH_TOPIC}" in result.output
    assert f"  camera_info:       {INFO_TOPIC}" in result.output
    assert "  joint_states:      /joint_states" in result.output
    assert "2023-11-14T22:13:19.900+00:00" in result.output


def test_inspect_json_with_verify(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan_bag", "ros2-sqlite3").path
    result = CliRunner().invoke(cli, ["inspect", str(rec), "--json", "--verify"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    depth = next(t for t in info["topics"] if t["topic"] == DEPTH_TOPIC)
    assert depth == {"topic": DEPTH_TOPIC, "type": "sensor_msgs/msg/Image", "count": 5, "read": 5}
    assert info["ingest_would_use"]["depth"] == DEPTH_TOPIC
    assert info["format"] == "ROS 2 bag (sqlite3)"


def test_inspect_says_why_ingest_cannot_use_it(real_data: Path) -> None:
    result = CliRunner().invoke(cli, ["inspect", str(real_data / "rosbag2_talker_sqlite3")])
    assert result.exit_code == 0
    assert "  error:             " in result.output and "no depth image topic" in result.output
    assert "note: rosbags returned no messages on /topic, /rosout" in result.output


def test_inspect_missing_path_is_a_usage_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["inspect", str(tmp_path / "nope.bag")])
    assert result.exit_code == 2 and "does not exist" in result.output
