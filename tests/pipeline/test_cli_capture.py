"""``cellscan capture`` against a real cell's stand-ins: the dry run, the RAPID module, the WAN-port URL."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hardware_fakes import FakeController, FakeDevice, FakeRealSense

from cellscan.pipeline.cli import cli
from cellscan.recordings.drivers import abb as abb_mod
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory

URL = "http://10.0.0.20"
START_DEG = [10.0, 20.0, -30.0, 0.0, 45.0, 90.0]


def test_dry_run_checks_the_cell_without_moving_it(monkeypatch: pytest.MonkeyPatch) -> None:
    # The CLI's driver reads the host clock: the controller sends on its 4 ms schedule of it.
    controller = FakeController(START_DEG, real_time=True, drift=0.0)
    monkeypatch.setitem(sys.modules, "pyrealsense2", FakeRealSense([FakeDevice("111")]))
    controller.install(monkeypatch)
    monkeypatch.setattr(abb_mod, "_check_reachable", lambda url, timeout_s: None)
    args = ["capture", "--camera", "realsense", "--robot", "abb", "--robot-url", URL, "--dry-run"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == "camera: RealSenseCamera 111 848x480, fx 594.0 fy 594.0, 1 mm per count"
    assert lines[-1] == "clocks: both stamp on host_monotonic; they can be related"
    assert any(line.startswith("robot clock: controller clock (EGM feedBack.time)") for line in lines)
    assert controller.stopped_cleanly and all(np.allclose(t, START_DEG) for t in controller.targets)


def test_the_abb_driver_needs_the_wan_port_address() -> None:
    result = CliRunner().invoke(cli, ["capture", "--camera", "realsense", "--robot", "abb", "--dry-run"])
    assert result.exit_code != 0
    last = result.output.strip().splitlines()[-1]
    assert last == "Error: --robot abb needs --robot-url http://<address of the controller's WAN port>"


def test_write_rapid_writes_the_module_for_the_trajectory(tmp_path: Path) -> None:
    q0 = np.deg2rad(START_DEG)
    traj = tmp_path / "plan.parquet"
    JointTrajectory(RobotModel.builtin().joint_names, np.array([0.0, 2.0]), np.array([q0, q0 + 0.1])).write(
        traj
    )
    out = tmp_path / "CellscanEGM.mod"
    args = ["capture", "--robot-url", URL, "--trajectory", str(traj), "--write-rapid", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert "[[10.0000,20.0000,-30.0000,0.0000,45.0000,90.0000]," in text
    assert "MoveAbsJ cellscan_start" in text and "EGMStop egm_id" in text
    result = CliRunner().invoke(cli, ["capture", "--robot-url", URL, "--write-rapid", str(out)])
    assert result.output.strip().splitlines()[-1] == (
        "Error: --write-rapid needs --trajectory (its first waypoint is the start pose)"
    )


def test_output_is_required_for_a_capture() -> None:
    result = CliRunner().invoke(cli, ["capture"])
    assert result.exit_code != 0
    assert result.output.strip().splitlines()[-1] == "Error: -o/--output is required (the recording to write)"
