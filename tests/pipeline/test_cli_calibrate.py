"""``cellscan calibrate`` through click's CliRunner, and calibrate's place in the DAG."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
from click.testing import CliRunner
from factory import write_scan

from cellscan.pipeline.cli import cli
from cellscan.pipeline.dag import order, required


def test_suggest_writes_a_trajectory_that_capture_reads(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["calibrate", "--suggest", "-o", str(tmp_path / "ws")])
    assert result.exit_code == 0, result.output
    assert "stops make every direction observable" in result.output
    path = tmp_path / "ws" / "calibrate" / "suggested_trajectory.parquet"
    table = pq.read_table(path)
    assert table.column_names[0] == "t_s" and len(table.column_names) == 7
    stops = [line for line in result.output.splitlines() if line.startswith("  tilted")]
    assert 4 <= len(stops) <= 9


def test_views_from_one_pose_fail_in_one_line(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    args = ["calibrate", str(rec), "-o", str(tmp_path / "ws"), "--initial", "0,0,0,0,0,0"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 1
    assert "Error: " in result.output and "views see the plane from one pose" in result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "ws" / "calibrate").exists()


def test_bad_plane_and_missing_recording(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    bad = CliRunner().invoke(cli, ["calibrate", str(rec), "-o", str(tmp_path / "ws"), "--plane", "y=2"])
    assert bad.exit_code == 1
    assert "--plane: 'y=2'; expected auto or z=HEIGHT in metres, such as z=0.30" in bad.output
    missing = CliRunner().invoke(cli, ["calibrate", "-o", str(tmp_path / "ws")])
    assert missing.exit_code == 2 and "RECORDING is required (or --suggest)" in missing.output


def test_calibrate_runs_before_merge_only_when_given() -> None:
    assert order("report").index("calibrate") < order("report").index("merge")
    assert "calibrate" not in required("report")
    assert {"ingest", "merge", "report"} <= required("report")
