"""Bad values are refused where they enter, with one line naming the option, field or file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from factory import DATA, write_scan

from cellscan.pipeline.cli import INTERRUPTED, cli
from cellscan.pipeline.config import load_config
from cellscan.pipeline.errors import ConfigError
from cellscan.recordings.sim.scenes import scene_path
from cellscan.stages.ingest import IngestSettings, ingest
from cellscan.stages.report.deviation import load_reference
from cellscan.stages.report.errors import ReportError

SCAN = str(DATA / "sim_part_a.mcap")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["report", "-o", "ws", "--reference", "REF", "--tolerance", "0"],
            "'--tolerance': '0': expected a number above 0 mm",
        ),
        (
            ["report", "-o", "ws", "--reference", "REF", "--tolerance", "-1"],
            "'--tolerance': '-1': expected a number above 0",
        ),
        (
            ["report", "-o", "ws", "--reference", "REF", "--tolerance", "nan"],
            "'--tolerance': 'nan': expected a number above 0",
        ),
        (
            ["report", "-o", "ws", "--reference", "REF", "--max-distance", "inf"],
            "'--max-distance': 'inf': expected",
        ),
        (
            ["report", "-o", "ws", "--reference", "REF", "--part-pose", "nan,0,0,0,0,0"],
            "'--part-pose': 'nan,0,0,0,0,0'",
        ),
        (
            ["ingest", SCAN, "-o", "ws", "--time-offset", "nan"],
            "'--time-offset': 'nan': expected a number from -4e+09 to 4e+09 s",
        ),
        (["ingest", SCAN, "-o", "ws", "--time-offset", "1e300"], "'--time-offset': '1e300': expected"),
        (
            ["ingest", SCAN, "-o", "ws", "--depth-scale", "0"],
            "'--depth-scale': '0': expected a number above 0 m",
        ),
        (["ingest", SCAN, "-o", "ws", "--depth-scale", "-0.001"], "'--depth-scale': '-0.001': expected"),
        (["ingest", SCAN, "-o", "ws", "--flange-T-camera", ""], "'--flange-T-camera': '': expected"),
        (["merge", "-o", "ws", "--voxel", "0"], "'--voxel': '0': expected a number above 0 m"),
        (["merge", "-o", "ws", "--threads", "0"], "'--threads': 0 is not in the range 1<=x<=256"),
        (
            ["merge", "-o", "ws", "--min-points", "10000000000000000000"],
            "'--min-points': 10000000000000000000 is not in",
        ),
        (["merge", "-o", "ws", "--omega", "-0.1"], "'--omega': '-0.1': expected a number at least 0 m"),
        (["capture", "-o", "rec", "--joint-offsets", "nan,0,0,0,0,0"], "'--joint-offsets': 'nan,0,0,0,0,0'"),
        (["capture", "-o", "rec", "--hand-eye", "nan,0,0,0,0,0"], "'--hand-eye': 'nan,0,0,0,0,0'"),
        (["capture", "-o", "rec", "--resolution", "10"], "'--resolution': '10'"),
        (
            ["capture", "-o", "rec", "--fps", "0"],
            "'--fps': '0': expected a number from 0 (excluded) to 1000 Hz",
        ),
    ],
)
def test_a_bad_number_is_a_usage_error_naming_the_option(
    tmp_path: Path, args: list[str], message: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    args = [str(scene_path("part_a")) if a == "REF" else a for a in args]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[camera]\ndepth_scale = 0.0\n", r"camera.depth_scale: 0.0; expected a number above 0"),
        ("[camera]\ndepth_scale = -0.001\n", r"camera.depth_scale: -0.001; expected a number above 0"),
        ("[camera]\ndepth_scale = nan\n", r"camera.depth_scale: nan is not a finite number"),
        (
            "[camera]\ntime_offset_s = 1e300\n",
            r"camera.time_offset_s: 1e\+300; expected a number within ±4e\+09",
        ),
        ("[hand_eye]\nxyz = [nan, 0, 0]\nrpy = [0, 0, 0]\n", r"hand_eye.xyz: nan is not a finite number"),
        ("[hand_eye]\nxyz = [60.0, 35.0, 60.0]\nrpy = [0, 0, 0]\n", None),
        (
            "[hand_eye]\nxyz = [60000.0, 0, 0]\nrpy = [0, 0, 0]\n",
            r"hand_eye.xyz: \[60000.0, 0.0, 0.0\] m is beyond 1000 m",
        ),
    ],
)
def test_the_cell_configuration_is_checked_field_by_field(
    tmp_path: Path, toml: str, message: str | None
) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(toml)
    if message is None:
        load_config(path)  # 60 m is odd but possible; the bound is for unit slips of 1000x
        return
    with pytest.raises(ConfigError, match=rf"^{path}: {message}"):
        load_config(path)


def test_a_binary_configuration_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff")
    with pytest.raises(
        ConfigError, match=rf"^{path}: not a text file \(byte 0 is not UTF-8\); expected TOML$"
    ):
        load_config(path)


def test_non_finite_and_reordered_joint_samples_are_counted_and_said(tmp_path: Path) -> None:
    def spoil(positions: np.ndarray) -> None:
        positions[3, 2] = np.nan
        positions[5, 0] = np.inf

    scan = write_scan(tmp_path / "scan.mcap", "mcap-ros2", edit_joints=spoil)
    out = tmp_path / "out"
    out.mkdir()
    summary = ingest(scan.path, IngestSettings(), out)
    assert summary.counts["joint_samples_skipped"] == {"non_finite": 2}
    assert "/joint_states: skipped 2 joint sample(s) with non-finite positions" in summary.warnings


def test_all_joint_samples_non_finite_says_so(tmp_path: Path) -> None:
    def spoil(positions: np.ndarray) -> None:
        positions[:, 1] = np.nan

    scan = write_scan(tmp_path / "scan.mcap", "mcap-ros2", edit_joints=spoil)
    out = tmp_path / "out"
    out.mkdir()
    summary = ingest(scan.path, IngestSettings(), out)
    n = len(scan.joint_stamps_ns)
    assert any(
        f"all {n} joint samples on /joint_states have non-finite positions" in w for w in summary.warnings
    )


def test_a_reference_with_nan_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "ref.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 0\nnan 0 0\n1 1 1\n"
    )
    with pytest.raises(
        ReportError, match=r"ref.ply: 1 point\(s\) of 3 have non-finite coordinates \(the first is point 1\)"
    ):
        load_reference(path, np.eye(4))


def test_a_cloud_reference_prints_nothing_of_open3d(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "ref.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 0\n1 1 1\n"
    )
    assert len(load_reference(path, np.eye(4)).points) == 2
    assert "Open3D" not in capfd.readouterr().err


def test_a_bad_urdf_says_why_in_one_line(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    urdf = tmp_path / "bad.urdf"
    urdf.write_text(
        '<robot name="x"><link name="a"/><joint name="j" type="revolute">'
        '<parent link="a"/><child link="b"/></joint></robot>'
    )
    result = CliRunner().invoke(cli, ["ingest", SCAN, "-o", str(tmp_path / "ws"), "--urdf", str(urdf)])
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {urdf}: not a valid URDF robot model (Joint [j] is of type REVOLUTE but it does not specify "
        "limits)\n"
    )
    assert capfd.readouterr().err == ""


def test_reference_and_compare_exclude_each_other(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli,
        ["report", "-o", str(tmp_path), "--reference", str(scene_path("part_a")), "--compare", str(tmp_path)],
    )
    assert result.exit_code == 2 and "--reference and --compare exclude each other" in result.output


@pytest.mark.slow
def test_ctrl_c_exits_130_with_one_line(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from cellscan.pipeline.cli import main; main()",
            "capture",
            "-o",
            str(rec),
            "--scene",
            "part_a",
            "--resolution",
            "96x54",
            "--pace",
            "realtime",
            "--max-frames",
            "300",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not any(p.name.startswith(rec.name) for p in tmp_path.iterdir()):
        assert child.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(1.0)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=60)
    assert child.returncode == INTERRUPTED, err
    assert err.strip().splitlines()[-1] == "interrupted"
    assert "Traceback" not in err


@pytest.mark.parametrize("where", ["under_a_file", "read_only", "proc"])
def test_a_workspace_that_cannot_be_written_is_one_line(tmp_path: Path, where: str) -> None:
    if where == "under_a_file":
        (tmp_path / "file").write_text("x")
        ws = tmp_path / "file" / "ws"
    elif where == "read_only":
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only folders")
        (tmp_path / "ro").mkdir(mode=0o555)
        ws = tmp_path / "ro" / "ws"
    else:
        ws = Path("/proc/cellscan-ws")
    result = CliRunner().invoke(cli, ["ingest", SCAN, "-o", str(ws)])
    assert result.exit_code == 1, result.output
    assert result.output.startswith(f"Error: {ws}: cannot create the workspace (")
    assert len(result.output.splitlines()) == 1


def test_the_warm_up_compiles_both_depth_types_and_distances() -> None:
    from cellscan.pipeline.warm import compile_distances, compile_kernels

    assert compile_kernels() > 0 and compile_distances() > 0


def test_non_finite_points_never_reach_the_distance_kernels() -> None:
    import open3d as o3d

    from cellscan.recordings.geometry.errors import GeometryError
    from cellscan.recordings.geometry.surface import signed_distances

    box = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.1)
    points = np.array([[0.05, 0.05, 0.2], [np.nan, 0.0, 0.0]])
    with pytest.raises(
        GeometryError, match=r"^1 of 2 points have non-finite coordinates \(the first is point 1\)"
    ):
        signed_distances(points, box)


def test_a_cloud_corrupted_in_place_is_refused_by_the_report(end_to_end_copy: Path) -> None:
    cloud = end_to_end_copy / "merge" / "cloud.ply"
    data = bytearray(cloud.read_bytes())
    data[-100:] = b"\xff" * 100  # NaN-ish garbage in the last points, same size
    cloud.write_bytes(bytes(data))
    result = CliRunner().invoke(
        cli,
        [
            "report",
            "-o",
            str(end_to_end_copy),
            "--reference",
            str(scene_path("part_a")),
            "--force",
            "--part-pose",
            "1.1,0,0,0,0,0",
        ],
    )
    assert result.exit_code == 1
    assert result.output.startswith(f"Error: {cloud}: differs from what `cellscan merge` wrote")
