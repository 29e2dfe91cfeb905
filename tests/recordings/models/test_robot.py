"""Tests of the robot model and forward kinematics (cellscan.recordings.models.robot)."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellscan.recordings.models.errors import RobotModelError
from cellscan.recordings.models.robot import BUILTIN_URDF, JointLimit, RobotModel

# The ROS-Industrial abb_irb2600_support table: name, origin xyz, axis, lower, upper, max velocity.
TABLE: list[tuple[str, tuple[float, float, float], tuple[float, float, float], float, float, float]] = [
    ("joint_1", (0.0, 0.0, 0.445), (0.0, 0.0, 1.0), -3.14159, 3.14159, 3.054),
    ("joint_2", (0.15, 0.0, 0.0), (0.0, 1.0, 0.0), -2.705, 1.658, 3.054),
    ("joint_3", (0.0, 0.0, 0.7), (0.0, 1.0, 0.0), -2.705, 1.309, 3.054),
    ("joint_4", (0.0, 0.0, 0.115), (1.0, 0.0, 0.0), -6.981, 6.981, 6.283),
    ("joint_5", (0.795, 0.0, 0.0), (0.0, 1.0, 0.0), -2.094, 2.094, 6.283),
    ("joint_6", (0.085, 0.0, 0.0), (1.0, 0.0, 0.0), -6.981, 6.981, 8.727),
]
JOINTS = [row[0] for row in TABLE]
TOOL0_AT_ZERO = np.array([1.030, 0.0, 1.260])
TOL = 1e-9

# Built once: the hypothesis tests cannot take function-scoped fixtures, and loading costs a parse.
_BUILTIN = RobotModel.builtin()


@pytest.fixture
def robot() -> RobotModel:
    return _BUILTIN


# --------------------------------------------------------------------------------------------------
# Independent reference FK: plain numpy from the table


def rot(axis: tuple[float, float, float], angle: float) -> npt.NDArray[np.float64]:
    """Rodrigues rotation about a unit axis."""
    k = np.asarray(axis, dtype=np.float64)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: npt.NDArray[np.float64] = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def homogeneous(r: npt.NDArray[np.float64], t: tuple[float, float, float]) -> npt.NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = t
    return out


def rpy(roll: float, pitch: float, yaw: float) -> npt.NDArray[np.float64]:
    """URDF convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    return rot((0, 0, 1), yaw) @ rot((0, 1, 0), pitch) @ rot((1, 0, 0), roll)


def reference_fk(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    pose = np.eye(4)
    for (_, origin, axis, *_), angle in zip(TABLE, q, strict=True):
        pose = pose @ homogeneous(np.eye(3), origin) @ homogeneous(rot(axis, angle), (0.0, 0.0, 0.0))
    return pose @ homogeneous(rpy(0.0, math.pi / 2, 0.0), (0.0, 0.0, 0.0))


joint_vectors = st.tuples(
    *(st.floats(lo, hi, allow_nan=False, allow_infinity=False) for _, _, _, lo, hi, _ in TABLE)
).map(lambda values: np.array(values, dtype=np.float64))


# --------------------------------------------------------------------------------------------------
# Forward kinematics


def test_builtin_model_properties(robot: RobotModel) -> None:
    assert robot.joint_names == tuple(JOINTS)
    assert robot.flange_frame == "tool0"
    assert robot.base_frame == "base_link"
    assert robot.source == "built-in ABB IRB 2600-12/1.65"
    assert robot.urdf_text == BUILTIN_URDF.read_text(encoding="utf-8")
    assert robot.limits == {name: JointLimit(lo, hi, vel) for name, _, _, lo, hi, vel in TABLE}


def test_fk_at_zero(robot: RobotModel) -> None:
    pose = robot.fk(np.zeros(6))
    assert pose.shape == (4, 4)
    assert pose.dtype == np.float64
    np.testing.assert_allclose(pose[:3, 3], TOOL0_AT_ZERO, atol=TOL, rtol=0)
    np.testing.assert_allclose(pose[:3, :3], rpy(0.0, math.pi / 2, 0.0), atol=TOL, rtol=0)
    np.testing.assert_array_equal(pose[3], [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize(
    ("q", "position"),
    [
        # joint_1 = 90 deg swings the arm from +x to +y about the base z axis.
        ([math.pi / 2, 0, 0, 0, 0, 0], [0.0, 1.030, 1.260]),
        # joint_2 = 90 deg about y at the shoulder (0.15, 0, 0.445): the lever (0.88, 0, 0.815)
        # becomes (0.815, 0, -0.88).
        ([0, math.pi / 2, 0, 0, 0, 0], [0.965, 0.0, -0.435]),
        # joint_3 = 90 deg about y at the elbow (0.15, 0, 1.145): the lever (0.88, 0, 0.115)
        # becomes (0.115, 0, -0.88).
        ([0, 0, math.pi / 2, 0, 0, 0], [0.265, 0.0, 0.265]),
        # joint_3 = -90 deg: the lever becomes (-0.115, 0, 0.88).
        ([0, 0, -math.pi / 2, 0, 0, 0], [0.035, 0.0, 2.025]),
        # Wrist joints 4 and 6 roll about the forearm axis, which tool0 lies on: position unchanged.
        ([0, 0, 0, 1.0, 0, -2.0], [1.030, 0.0, 1.260]),
        # joint_5 = 90 deg about y at the wrist (0.945, 0, 1.26): the lever (0.085, 0, 0) points down.
        ([0, 0, 0, 0, math.pi / 2, 0], [0.945, 0.0, 1.175]),
    ],
)
def test_fk_hand_checked(robot: RobotModel, q: list[float], position: list[float]) -> None:
    np.testing.assert_allclose(robot.fk(np.array(q))[:3, 3], position, atol=TOL, rtol=0)


def test_fk_joint_1_rotates_tool_orientation(robot: RobotModel) -> None:
    pose = robot.fk(np.array([math.pi / 2, 0, 0, 0, 0, 0]))
    expected = rot((0, 0, 1), math.pi / 2) @ rpy(0.0, math.pi / 2, 0.0)
    np.testing.assert_allclose(pose[:3, :3], expected, atol=TOL, rtol=0)


@settings(max_examples=200, deadline=None)
@given(q=joint_vectors)
def test_fk_matches_reference(q: npt.NDArray[np.float64]) -> None:
    robot = _BUILTIN
    np.testing.assert_allclose(robot.fk(q), reference_fk(q), atol=TOL, rtol=0)


@settings(max_examples=50, deadline=None)
@given(qs=st.lists(joint_vectors, min_size=1, max_size=8))
def test_fk_batch_equals_rows(qs: list[npt.NDArray[np.float64]]) -> None:
    batch = np.stack(qs)
    poses = _BUILTIN.fk(batch)
    assert poses.shape == (len(qs), 4, 4)
    for row, pose in zip(batch, poses, strict=True):
        np.testing.assert_array_equal(pose, _BUILTIN.fk(row))
        np.testing.assert_allclose(pose, reference_fk(row), atol=TOL, rtol=0)


def test_fk_empty_batch(robot: RobotModel) -> None:
    assert robot.fk(np.zeros((0, 6))).shape == (0, 4, 4)


@pytest.mark.parametrize("shape", [(5,), (2, 7), (1, 2, 6)])
def test_fk_rejects_bad_shape(robot: RobotModel, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=re.escape("fk expects joint positions of shape (6,) or (N, 6)")):
        robot.fk(np.zeros(shape))


def test_fk_relative_to_non_root_base_frame() -> None:
    # Expressing poses in link_1 removes joint_1's rotation and the 0.445 m base height.
    model = RobotModel.from_urdf_file(BUILTIN_URDF, base_frame="link_1")
    q = np.array([0.7, 0.3, -0.4, 1.1, 0.5, -0.9])
    base_t_link1 = homogeneous(rot((0, 0, 1), 0.7), (0.0, 0.0, 0.445))
    expected = np.linalg.inv(base_t_link1) @ reference_fk(q)
    np.testing.assert_allclose(model.fk(q), expected, atol=TOL, rtol=0)


def test_fk_other_flange_frame() -> None:
    model = RobotModel.from_urdf_file(BUILTIN_URDF, flange_frame="link_6")
    np.testing.assert_allclose(model.fk(np.zeros(6)), homogeneous(np.eye(3), (1.030, 0, 1.260)), atol=TOL)


# --------------------------------------------------------------------------------------------------
# The URDF file itself


def _attr(element: ET.Element, child: str, name: str) -> str:
    found = element.find(child)
    assert found is not None, f"{element.get('name')} has no <{child}>"
    value = found.get(name)
    assert value is not None, f"{element.get('name')} <{child}> has no {name}"
    return value


def _floats(element: ET.Element, child: str, name: str) -> list[float]:
    return [float(v) for v in _attr(element, child, name).split()]


def test_urdf_file_agrees_with_table() -> None:
    root = ET.parse(BUILTIN_URDF).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert set(joints) == {*JOINTS, "joint_6-tool0"}
    assert [link.get("name") for link in root.iter("link")] == [
        "base_link",
        *(f"link_{i}" for i in range(1, 7)),
        "tool0",
    ]
    for i, (name, origin, axis, lower, upper, velocity) in enumerate(TABLE, start=1):
        joint = joints[name]
        assert joint.get("type") == "revolute"
        assert _attr(joint, "parent", "link") == ("base_link" if i == 1 else f"link_{i - 1}")
        assert _attr(joint, "child", "link") == f"link_{i}"
        assert _floats(joint, "origin", "xyz") == list(origin)
        assert _floats(joint, "origin", "rpy") == [0.0, 0.0, 0.0]
        assert _floats(joint, "axis", "xyz") == list(axis)
        assert float(_attr(joint, "limit", "lower")) == lower
        assert float(_attr(joint, "limit", "upper")) == upper
        assert float(_attr(joint, "limit", "velocity")) == velocity
    tool = joints["joint_6-tool0"]
    assert tool.get("type") == "fixed"
    assert _attr(tool, "parent", "link") == "link_6"
    assert _attr(tool, "child", "link") == "tool0"
    assert _floats(tool, "origin", "xyz") == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(_floats(tool, "origin", "rpy"), [0, math.pi / 2, 0], atol=1e-15)


# --------------------------------------------------------------------------------------------------
# Joint-name matching


def test_order_joints_shuffled(robot: RobotModel) -> None:
    names = ["joint_3", "joint_1", "joint_6", "joint_2", "joint_5", "joint_4"]
    idx = robot.order_joints(names, source="bag.mcap /joint_states")
    assert [names[i] for i in idx] == JOINTS
    positions = np.array([3.0, 1.0, 6.0, 2.0, 5.0, 4.0])
    np.testing.assert_array_equal(positions[idx], [1, 2, 3, 4, 5, 6])


def test_order_joints_ignores_extra_names(robot: RobotModel) -> None:
    names = ["gripper", "joint_2", "joint_1", "turntable", "joint_3", "joint_4", "joint_5", "joint_6"]
    idx = robot.order_joints(names, source="bag.mcap /joint_states")
    assert [names[i] for i in idx] == JOINTS


def test_order_joints_with_prefix(robot: RobotModel) -> None:
    names = [f"robot1_{j}" for j in reversed(JOINTS)] + ["robot1_gripper"]
    idx = robot.order_joints(names, source="bag.mcap /joint_states")
    assert [names[i] for i in idx] == [f"robot1_{j}" for j in JOINTS]


def test_order_joints_ambiguous_prefix(robot: RobotModel) -> None:
    names = [f"{p}_{j}" for p in ("left", "right") for j in JOINTS]
    with pytest.raises(RobotModelError, match=re.escape("; ambiguous prefixes: ['left_', 'right_']")):
        robot.order_joints(names, source="bag.mcap /joint_states")


def test_order_joints_missing(robot: RobotModel) -> None:
    names = ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5"]
    expected = (
        "bag.mcap /joint_states: joint names ['joint_1', 'joint_2', 'joint_3', 'joint_4', 'joint_5'] "
        "do not match the robot model (built-in ABB IRB 2600-12/1.65) which expects "
        "['joint_1', 'joint_2', 'joint_3', 'joint_4', 'joint_5', 'joint_6']; missing: ['joint_6']"
    )
    with pytest.raises(RobotModelError, match=f"^{re.escape(expected)}$"):
        robot.order_joints(names, source="bag.mcap /joint_states")


def test_order_joints_other_names(robot: RobotModel) -> None:
    with pytest.raises(RobotModelError, match=re.escape("missing: ['joint_1', 'joint_2', 'joint_3',")):
        robot.order_joints(["a", "b"], source="x")


# --------------------------------------------------------------------------------------------------
# Loading errors


def test_invalid_urdf_string() -> None:
    with pytest.raises(
        RobotModelError,
        match="^" + re.escape("/robot_description: not a valid URDF robot model (") + r".+\)$",
    ):
        RobotModel.from_urdf_string("<robot name='x'>", source="/robot_description")


def test_missing_flange_frame() -> None:
    with pytest.raises(
        RobotModelError,
        match="^"
        + re.escape(
            "built-in ABB IRB 2600-12/1.65: flange frame 'flange' not found in the robot model; "
            "available frames: ['base_link', 'joint_1', 'link_1',"
        ),
    ):
        RobotModel.from_urdf_file(BUILTIN_URDF, flange_frame="flange", source="built-in ABB IRB 2600-12/1.65")


def test_missing_base_frame(tmp_path: Path) -> None:
    path = tmp_path / "robot.urdf"
    path.write_text(BUILTIN_URDF.read_text(encoding="utf-8"), encoding="utf-8")
    with pytest.raises(RobotModelError, match=re.escape(f"{path}: base frame 'world' not found")):
        RobotModel.from_urdf_file(path, base_frame="world")


def test_unreadable_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.urdf"
    with pytest.raises(RobotModelError, match=re.escape(f"{path}: cannot read URDF file (")):
        RobotModel.from_urdf_file(path)


def test_urdf_file_with_garbage(tmp_path: Path) -> None:
    path = tmp_path / "garbage.urdf"
    path.write_text("not xml at all", encoding="utf-8")
    with pytest.raises(RobotModelError, match=re.escape(f"{path}: not a valid URDF robot model")):
        RobotModel.from_urdf_file(path)


def test_continuous_joint_rejected() -> None:
    text = """<robot name="r">
      <link name="base_link"/><link name="tool0"/>
      <joint name="spin" type="continuous">
        <parent link="base_link"/><child link="tool0"/><axis xyz="0 0 1"/>
      </joint>
    </robot>"""
    with pytest.raises(
        RobotModelError,
        match=re.escape(
            "<string>: joint 'spin' is JointModelRUBZ (nq=2); only 1-DoF revolute or prismatic joints"
        ),
    ):
        RobotModel.from_urdf_string(text)


def test_prismatic_joint_supported() -> None:
    text = """<robot name="r">
      <link name="base_link"/><link name="tool0"/>
      <joint name="slide" type="prismatic">
        <parent link="base_link"/><child link="tool0"/><axis xyz="1 0 0"/>
        <limit lower="0" upper="0.5" effort="1" velocity="0.2"/>
      </joint>
    </robot>"""
    model = RobotModel.from_urdf_string(text)
    assert model.joint_names == ("slide",)
    assert model.limits == {"slide": JointLimit(0.0, 0.5, 0.2)}
    np.testing.assert_allclose(model.fk(np.array([0.3]))[:3, 3], [0.3, 0.0, 0.0], atol=TOL)
