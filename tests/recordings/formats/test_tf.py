from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.formats.tf import TransformTree, invert, transform_to_matrix

T = get_typestore(Stores.ROS2_HUMBLE).types


def matrix(xyz: list[float], rpy: list[float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    out[:3, 3] = xyz
    return out


def stamped(parent: str, child: str, m: np.ndarray) -> Any:
    q = Rotation.from_matrix(m[:3, :3]).as_quat()
    transform = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
        rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=parent
    )
    return T["geometry_msgs/msg/TransformStamped"](header=header, child_frame_id=child, transform=transform)


def tree(*edges: tuple[str, str, np.ndarray]) -> TransformTree:
    t = TransformTree()
    t.add_message(T["tf2_msgs/msg/TFMessage"](transforms=[stamped(*e) for e in edges]))
    return t


A = matrix([0.05, 0.0, 0.08], [0.0, -np.pi / 2, 0.0])
B = matrix([0.0, 0.015, 0.0], [0.0, 0.0, 0.0])
C = matrix([0.0, 0.0, 0.0], [-np.pi / 2, 0.0, -np.pi / 2])


def test_chain_composes_parent_to_child() -> None:
    t = tree(
        ("tool0", "camera_link", A),
        ("camera_link", "camera_depth_frame", B),
        ("camera_depth_frame", "optical", C),
    )
    np.testing.assert_allclose(t.lookup("tool0", "optical"), A @ B @ C, atol=1e-12)
    np.testing.assert_allclose(t.lookup("optical", "tool0"), invert(A @ B @ C), atol=1e-12)


def test_lookup_across_branches() -> None:
    t = tree(("base", "a", A), ("base", "b", B))
    np.testing.assert_allclose(t.lookup("a", "b"), invert(A) @ B, atol=1e-12)


def test_leading_slash_frames_are_the_same_frame() -> None:
    t = tree(("/tool0", "/cam", A))
    np.testing.assert_allclose(t.lookup("tool0", "cam"), A, atol=1e-12)


def test_unconnected_frames_name_what_exists() -> None:
    t = tree(("base", "a", A), ("other", "b", B))
    with pytest.raises(
        RecordingContentError, match=r"^/tf_static: no chain from a to b; frames present: a, b, base, other$"
    ):
        t.lookup("a", "b")


def test_message_conversion_round_trips() -> None:
    m = matrix([1.0, -2.0, 3.0], [0.3, -0.2, 0.1])
    np.testing.assert_allclose(transform_to_matrix(stamped("p", "c", m).transform), m, atol=1e-12)
    np.testing.assert_allclose(invert(m) @ m, np.eye(4), atol=1e-12)


def broken(parent: str, child: str, quat: tuple[float, float, float, float], xyz: float = 0.0) -> Any:
    transform = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=xyz, y=0.0, z=0.0),
        rotation=T["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
    )
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=parent
    )
    return T["geometry_msgs/msg/TransformStamped"](header=header, child_frame_id=child, transform=transform)


@pytest.mark.parametrize(
    ("quat", "xyz"),
    [((0.0, 0.0, 0.0, 0.0), 0.0), ((np.nan, 0.0, 0.0, 1.0), 0.0), ((0.0, 0.0, 0.0, 1.0), np.inf)],
)
def test_a_broken_transform_is_refused_where_it_is_used(
    quat: tuple[float, float, float, float], xyz: float
) -> None:
    """Found by the fuzz campaign: a zero quaternion raised scipy's ValueError, NaN gave a NaN hand-eye."""
    with pytest.raises(RecordingContentError, match="expected finite numbers and a non-zero quaternion"):
        transform_to_matrix(broken("tool0", "camera_link", quat, xyz).transform)
    t = TransformTree()
    message = [
        broken("tool0", "camera_link", quat, xyz),
        stamped("camera_link", "optical", C),
        stamped("base", "tool0", A),
    ]
    t.add_message(T["tf2_msgs/msg/TFMessage"](transforms=message))
    with pytest.raises(RecordingContentError, match=r"^/tf_static: tool0 -> camera_link has translation"):
        t.lookup("tool0", "optical")
    # Links off the path still read.
    np.testing.assert_allclose(t.lookup("camera_link", "optical"), C, atol=1e-12)
    np.testing.assert_allclose(t.lookup("base", "tool0"), A, atol=1e-12)


@pytest.mark.parametrize("scale", [1e308, 5e-324])
def test_a_huge_or_tiny_quaternion_is_still_its_rotation(scale: float) -> None:
    """Found by the fuzz campaign: scipy's norm overflowed and gave a zero matrix for (1e308, 1e308, 0, 1)."""
    quat = (scale, scale, 0.0, 0.0)
    expected = Rotation.from_quat([1.0, 1.0, 0.0, 0.0]).as_matrix()
    np.testing.assert_allclose(
        transform_to_matrix(broken("p", "c", quat).transform)[:3, :3], expected, atol=1e-12
    )
