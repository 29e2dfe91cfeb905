"""``cellscan ingest`` through click's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner
from factory import write_scan

from cellscan.pipeline.cli import cli


def test_ingest_writes_workspace_and_skips_when_unchanged(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    ws = tmp_path / "ws"
    first = CliRunner().invoke(cli, ["ingest", str(rec), "-o", str(ws)])
    assert first.exit_code == 0, first.output
    assert "ingest: 5 frames 32x24 (depth scale 0.001 m from default for 16UC1)" in first.output
    assert (ws / "ingest" / "manifest.json").is_file()
    second = CliRunner().invoke(cli, ["ingest", str(rec), "-o", str(ws)])
    assert second.exit_code == 0 and "ingest: up to date" in second.output
    third = CliRunner().invoke(cli, ["ingest", str(rec), "-o", str(ws), "--force"])
    assert third.exit_code == 0 and "ingest: 5 frames" in third.output


def test_ingest_options_reach_the_manifest(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    ws = tmp_path / "ws"
    args = [
        "ingest",
        str(rec),
        "-o",
        str(ws),
        "--depth-scale",
        "0.0005",
        "--time-offset",
        "0.01",
        "--flange-T-camera",
        "0.1,0,0.05,0,0,0",
    ]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    manifest = json.loads((ws / "ingest" / "manifest.json").read_text())
    assert manifest["parameters"]["depth_scale"] == 0.0005
    assert manifest["parameters"]["time_offset_s"] == 0.01
    assert manifest["parameters"]["flange_T_camera"][3] == 0.1
    assert manifest["counts"]["hand_eye_source"] == "settings"


def test_config_file_and_cli_precedence(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    config = tmp_path / "cell.toml"
    config.write_text("[camera]\ndepth_scale = 0.002\ntime_offset_s = 0.02\n")
    ws = tmp_path / "ws"
    result = CliRunner().invoke(
        cli, ["ingest", str(rec), "-o", str(ws), "-c", str(config), "--time-offset", "0.0"]
    )
    assert result.exit_code == 0, result.output
    params = json.loads((ws / "ingest" / "manifest.json").read_text())["parameters"]
    assert params["depth_scale"] == 0.002 and params["time_offset_s"] == 0.0


def test_bad_input_is_one_line_and_nonzero(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bag"
    bad.write_text("not a bag")
    result = CliRunner().invoke(cli, ["ingest", str(bad), "-o", str(tmp_path / "ws")])
    assert result.exit_code == 1
    assert (
        result.output
        == f"Error: {bad}: not a recording (starts with b'not a ba'); expected a ROS 1 bag, an MCAP file or a ROS 2 bag folder\n"
    )
    assert not (tmp_path / "ws" / "ingest").exists()


def test_bad_config_is_one_line(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    config = tmp_path / "cell.toml"
    config.write_text("[robot]\nurdf = 3\n")
    result = CliRunner().invoke(cli, ["ingest", str(rec), "-o", str(tmp_path / "ws"), "-c", str(config)])
    assert result.exit_code == 1
    assert result.output == f"Error: {config}: robot.urdf: expected a string, got 3\n"


def test_bad_transform_option(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    result = CliRunner().invoke(
        cli, ["ingest", str(rec), "-o", str(tmp_path / "ws"), "--flange-T-camera", "1,2"]
    )
    assert result.exit_code == 2
    assert (
        "Invalid value for '--flange-T-camera': '1,2': expected x,y,z,roll,pitch,yaw or x,y,z,qx,qy,qz,qw "
        "(m, rad); got 2 numbers" in result.output
    )


def test_warnings_go_to_stderr_even_when_quiet(tmp_path: Path) -> None:
    rec = write_scan(tmp_path / "scan.mcap", "mcap-ros2", with_tf_static=False).path
    result = CliRunner().invoke(cli, ["-q", "ingest", str(rec), "-o", str(tmp_path / "ws")])
    assert result.exit_code == 0
    assert result.stdout == ""
    assert "warning: no flange_T_camera" in result.stderr


def test_help_is_for_newcomers() -> None:
    result = CliRunner().invoke(cli, ["ingest", "--help"])
    assert result.exit_code == 0
    for text in ("RECORDING", "--flange-T-camera", "--depth-topic", "/robot_description", "Example"):
        assert text in result.output
