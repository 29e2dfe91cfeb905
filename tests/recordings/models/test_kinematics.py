"""Tests of inverse kinematics and camera aiming (cellscan.recordings.models.kinematics)."""

from __future__ import annotations

import numpy as np
import pytest

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.models.errors import IKError
from cellscan.recordings.models.kinematics import camera_ik, look_at, solve_ik
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.sim.synthetic import LINK_T_OPTICAL, pose

ROBOT = RobotModel.builtin()
LOWER = np.array([ROBOT.limits[j].lower for j in ROBOT.joint_names])
UPPER = np.array([ROBOT.limits[j].upper for j in ROBOT.joint_names])
HOME = np.array([0.0, 0.3, 0.1, 0.0, np.pi / 2 - 0.4, 0.0])


def random_configurations(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(np.maximum(LOWER, -np.pi), np.minimum(UPPER, np.pi), size=(count, len(LOWER)))


def test_ik_round_trips_fk_from_a_fixed_home_seed() -> None:
    for q in random_configurations(50, seed=7):
        target = ROBOT.fk(q)
        solution = solve_ik(ROBOT, target, HOME)
        assert np.all(solution >= LOWER) and np.all(solution <= UPPER)
        reached = ROBOT.fk(solution)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-9
        np.testing.assert_allclose(reached[:3, :3], target[:3, :3], atol=1e-9)


def test_ik_keeps_the_seed_branch_when_the_seed_is_close() -> None:
    for q in random_configurations(20, seed=11):
        solution = solve_ik(ROBOT, ROBOT.fk(q), q + 0.02)
        np.testing.assert_allclose(solution, q, atol=1e-7)


def test_camera_ik_puts_the_camera_at_the_target() -> None:
    flange_T_camera = pose((0.0, 0.035, 0.06), (0.0, -np.pi / 2, 0.0)) @ LINK_T_OPTICAL
    target = look_at([1.0, 0.2, 0.5], [1.1, 0.1, 0.0])
    q = camera_ik(ROBOT, target, flange_T_camera, HOME)
    np.testing.assert_allclose(ROBOT.fk(q) @ flange_T_camera, target, atol=1e-9)


def test_unreachable_target_raises_pinned_one_line_message() -> None:
    target = np.eye(4)
    target[:3, 3] = (3.0, 0.0, 1.0)
    pattern = (
        r"^IK: no joint solution reaches base_T_flange at \(3\.000, 0\.000, 1\.000\) m; "
        r"best residual [0-9.e+-]+ m, [0-9.e+-]+ rad after 25 starts$"
    )
    with pytest.raises(IKError, match=pattern):
        solve_ik(ROBOT, target, HOME)
    assert issubclass(IKError, RecordingError)


def test_ik_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="solve_ik expects"):
        solve_ik(ROBOT, np.eye(3), HOME)


def test_look_at_points_z_at_the_target_with_an_optical_frame() -> None:
    eye, target = np.array([1.0, -0.3, 0.6]), np.array([1.2, 0.1, 0.05])
    pose_ = look_at(eye, target)
    rotation = pose_[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(pose_[:3, 3], eye)
    direction = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(rotation[:, 2], direction, atol=1e-12)
    assert rotation[2, 1] < 0  # image y (down) points down in the world: up_hint is up in the image
    assert abs(rotation[2, 0]) < 1e-12  # x (right) is horizontal


def test_look_at_straight_down_uses_the_hint_or_a_fallback() -> None:
    down = look_at([1.0, 0.0, 0.5], [1.0, 0.0, 0.0], up_hint=(1.0, 0.0, 0.0))
    np.testing.assert_allclose(down[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(down[:3, 1], [-1.0, 0.0, 0.0], atol=1e-12)  # image up = +x
    degenerate = look_at([1.0, 0.0, 0.5], [1.0, 0.0, 0.0])  # view parallel to the default hint
    np.testing.assert_allclose(degenerate[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    assert np.linalg.det(degenerate[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="coincide"):
        look_at([1.0, 0.0, 0.0], [1.0, 0.0, 0.0])
