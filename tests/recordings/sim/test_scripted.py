"""Tests of the scripted scan and calibration trajectories (cellscan.recordings.sim.scripted)."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Literal

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.models.kinematics import look_at
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory
from cellscan.recordings.sim import scenes, scripted
from cellscan.recordings.sim.errors import ScriptedTrajectoryError
from cellscan.recordings.sim.synthetic import pose

ROBOT = RobotModel.builtin()
PARTS = ("part_a", "part_b", "part_c", "part_d")
KINDS: tuple[Literal["arc", "raster"], ...] = ("arc", "raster")
NEAR_M, FAR_M = 0.30, 0.45  # the seed paper's acceptable camera range
# part_a's tower rises 260 mm above its plate, more than the 150 mm range band: near the tower the axis
# must see the plate from beyond 0.45 m to keep the tower out of the camera's minimum range.
MIN_IN_RANGE = {"part_a": 0.6}


@pytest.fixture(scope="module")
def scans() -> dict[tuple[str, str], JointTrajectory]:
    return {(p, k): scripted.scan_trajectory(p, kind=k) for p, k in itertools.product(PARTS, KINDS)}


def camera_poses(trajectory: JointTrajectory) -> np.ndarray:
    return ROBOT.fk(trajectory.positions) @ scripted.DEFAULT_FLANGE_T_CAMERA


def axis_hits(part: str, cameras: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the optical axis to the first surface (part or table), and whether that point lies
    in the part's bounding box (a through-hole shows the table inside it)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.t.geometry.TriangleMesh.from_legacy(scenes.place(scenes.load(part), scripted.DEFAULT_BASE_T_PART))
    )
    scene.add_triangles(
        o3d.t.geometry.TriangleMesh.from_legacy(
            scenes.place(scenes.load("table"), scripted.DEFAULT_BASE_T_PART)
        )
    )
    rays = np.concatenate([cameras[:, :3, 3], cameras[:, :3, 2]], axis=1).astype(np.float32)
    distance = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy().astype(np.float64)
    hits = cameras[:, :3, 3] + distance[:, None] * cameras[:, :3, 2]
    part_T_base = np.linalg.inv(scripted.DEFAULT_BASE_T_PART)
    local = hits @ part_T_base[:3, :3].T + part_T_base[:3, 3]
    half = np.array(scenes.scene_info(part).bbox_m) / 2 + 0.005
    inside = (
        np.all(np.abs(local[:, :2]) <= half[:2], axis=1)
        & (local[:, 2] >= -0.005)
        & (local[:, 2] <= 2 * half[2])
    )
    return distance, inside


def joint_velocities(trajectory: JointTrajectory) -> np.ndarray:
    return np.diff(trajectory.positions, axis=0) / np.diff(trajectory.t_s)[:, None]


def assert_within_limits(trajectory: JointTrajectory) -> None:
    assert trajectory.joint_names == ROBOT.joint_names
    limits = [ROBOT.limits[j] for j in ROBOT.joint_names]
    lower, upper = np.array([x.lower for x in limits]), np.array([x.upper for x in limits])
    assert np.all(trajectory.positions >= lower) and np.all(trajectory.positions <= upper)
    velocity = np.abs(joint_velocities(trajectory)).max(axis=0)
    assert np.all(velocity <= [x.velocity for x in limits])


# --------------------------------------------------------------------------------------------------
# Scan trajectories


@pytest.mark.parametrize(("part", "kind"), list(itertools.product(PARTS, KINDS)))
def test_scan_is_reachable_within_limits_and_sampled_at_rate(
    scans: dict[tuple[str, str], JointTrajectory], part: str, kind: str
) -> None:
    trajectory = scans[part, kind]
    assert_within_limits(trajectory)
    steps = np.diff(trajectory.t_s)
    assert (
        trajectory.t_s[0] == 0.0
        and np.all(steps <= 1 / 30 + 1e-9)
        and np.median(steps) == pytest.approx(1 / 30)
    )
    velocity = np.abs(joint_velocities(trajectory))
    assert velocity[0].max() < 1e-2 and velocity[-1].max() < 1e-2  # starts and ends at rest


@pytest.mark.parametrize(("part", "kind"), list(itertools.product(PARTS, KINDS)))
def test_scan_keeps_the_part_in_range_along_the_optical_axis(
    scans: dict[tuple[str, str], JointTrajectory], part: str, kind: str
) -> None:
    distance, on_part = axis_hits(part, camera_poses(scans[part, kind]))
    assert np.all(np.isfinite(distance))
    in_range = (distance >= NEAR_M) & (distance <= FAR_M)
    assert in_range.mean() >= MIN_IN_RANGE.get(part, 0.95)
    assert distance.min() >= NEAR_M  # never closer than the camera's minimum range
    assert on_part.mean() >= 0.95  # looking at the part, not past it


def test_scans_are_mostly_in_range_overall(scans: dict[tuple[str, str], JointTrajectory]) -> None:
    inside = [
        (d >= NEAR_M) & (d <= FAR_M)
        for (p, _), t in scans.items()
        for d in [axis_hits(p, camera_poses(t))[0]]
    ]
    assert np.concatenate(inside).mean() >= 0.9


def test_arc_sees_the_ends_obliquely_and_raster_looks_down(
    scans: dict[tuple[str, str], JointTrajectory],
) -> None:
    for part in PARTS:
        arc_z = camera_poses(scans[part, "arc"])[:, 2, 2]  # z of the optical axis in the base frame
        raster_z = camera_poses(scans[part, "raster"])[:, 2, 2]
        elevation = np.degrees(np.arcsin(np.clip(-arc_z, -1.0, 1.0)))
        assert elevation.min() == pytest.approx(scripted.ARC_MIN_ELEVATION_DEG, abs=1.0)
        assert elevation.max() == pytest.approx(90.0, abs=0.5)
        np.testing.assert_allclose(raster_z, -1.0, atol=1e-6)


def test_scan_moves_the_camera_at_the_requested_speed(scans: dict[tuple[str, str], JointTrajectory]) -> None:
    trajectory = scans["part_c", "raster"]
    cameras = camera_poses(trajectory)
    speed = np.linalg.norm(np.diff(cameras[:, :3, 3], axis=0), axis=1) / np.diff(trajectory.t_s)
    assert speed.max() <= 0.05 * 1.02
    assert np.median(speed) == pytest.approx(0.05, rel=0.02)


def test_scan_trajectory_round_trips_parquet(
    scans: dict[tuple[str, str], JointTrajectory], tmp_path: Path
) -> None:
    trajectory = scans["part_d", "raster"]
    trajectory.write(tmp_path / "scan.parquet")
    back = JointTrajectory.read(tmp_path / "scan.parquet")
    assert back.joint_names == trajectory.joint_names
    np.testing.assert_array_equal(back.positions, trajectory.positions)


def test_scan_rejects_unknown_part_and_kind() -> None:
    with pytest.raises(ScriptedTrajectoryError, match=r"unknown part; expected one of part_a"):
        scripted.scan_trajectory("table")
    with pytest.raises(ScriptedTrajectoryError, match="kind must be 'arc' or 'raster'"):
        scripted.scan_trajectory("part_a", kind="spiral")  # type: ignore[arg-type]
    assert issubclass(ScriptedTrajectoryError, RecordingError)


def test_scan_out_of_reach_raises_with_the_pose() -> None:
    far = pose((2.5, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(
        ScriptedTrajectoryError, match=r"camera pose \d+ at \(2\.\d+, .* is out of reach \(IK:"
    ):
        scripted.scan_trajectory("part_d", base_T_part=far, kind="raster")


def test_scan_too_fast_raises_velocity_limit() -> None:
    with pytest.raises(ScriptedTrajectoryError, match=r"joint_\d moves at [0-9.]+ rad/s .* above its limit"):
        scripted.scan_trajectory("part_d", kind="arc", speed_m_s=20.0)


# --------------------------------------------------------------------------------------------------
# Calibration trajectory


@pytest.fixture(scope="module")
def calibration() -> tuple[JointTrajectory, list[tuple[float, float]]]:
    return scripted.calibration_trajectory()


def test_calibration_stops_are_stationary_and_timed(
    calibration: tuple[JointTrajectory, list[tuple[float, float]]],
) -> None:
    trajectory, windows = calibration
    assert_within_limits(trajectory)
    assert len(windows) == 9
    for i, (start, end) in enumerate(windows):
        assert start == pytest.approx(3.0 * i) and end - start == pytest.approx(1.0)
        inside = (trajectory.t_s >= start) & (trajectory.t_s <= end)
        assert inside.sum() >= 30
        np.testing.assert_array_equal(
            trajectory.positions[inside], np.tile(trajectory.positions[inside][0], (inside.sum(), 1))
        )
        # Interpolated anywhere in the window, the joints stay put.
        probe = trajectory.at(np.linspace(start, end, 7))
        np.testing.assert_array_equal(probe, np.tile(trajectory.positions[inside][0], (7, 1)))
    assert trajectory.duration_s == pytest.approx(windows[-1][1])


def test_calibration_stops_are_tilted_about_two_axes(
    calibration: tuple[JointTrajectory, list[tuple[float, float]]],
) -> None:
    trajectory, windows = calibration
    centre = np.array([1.1, 0.0, 0.0])
    straight_down = look_at(centre + np.array([0.0, 0.0, 0.38]), centre, up_hint=(1.0, 0.0, 0.0))[:3, :3]
    tilts = []
    for start, _ in windows:
        camera = ROBOT.fk(trajectory.at(start)) @ scripted.DEFAULT_FLANGE_T_CAMERA
        about_x, about_y, about_z = Rotation.from_matrix(straight_down.T @ camera[:3, :3]).as_euler(
            "XYZ", degrees=True
        )
        assert about_z == pytest.approx(0.0, abs=1e-6)
        tilts.append((about_x, about_y))
        # The optical axis meets the table at the centre after the standoff; its angle to the normal is
        # the combined tilt.
        axis = camera[:3, 2]
        np.testing.assert_allclose(camera[:3, 3] + 0.38 * axis, centre, atol=1e-6)
        expected = np.degrees(np.arccos(np.cos(np.radians(about_x)) * np.cos(np.radians(about_y))))
        assert np.degrees(np.arccos(-axis[2])) == pytest.approx(expected, abs=1e-6)
    grid = sorted(itertools.product((-25.0, 0.0, 25.0), repeat=2))
    np.testing.assert_allclose(sorted(np.round(tilts, 6).tolist()), grid, atol=1e-6)


def test_calibration_moves_start_and_end_at_rest(
    calibration: tuple[JointTrajectory, list[tuple[float, float]]],
) -> None:
    trajectory, windows = calibration
    velocity = np.abs(joint_velocities(trajectory)).max(axis=1)
    for (_, end), (start, _) in itertools.pairwise(windows):
        moving = (trajectory.t_s[:-1] >= end) & (trajectory.t_s[1:] <= start)
        assert velocity[moving].max() > 0.05  # it does move
        edge = np.isclose(trajectory.t_s[:-1], end) | np.isclose(trajectory.t_s[1:], start)
        assert velocity[edge].max() < 0.05  # cosine blend: slow at both ends


def test_calibration_custom_grid_and_rate() -> None:
    trajectory, windows = scripted.calibration_trajectory(
        tilts_deg=(-20.0, 20.0), dwell_s=0.5, move_s=1.5, rate_hz=10.0
    )
    assert len(windows) == 4
    assert windows[-1] == pytest.approx((6.0, 6.5))
    assert np.all(np.diff(trajectory.t_s) <= 0.1 + 1e-9)
