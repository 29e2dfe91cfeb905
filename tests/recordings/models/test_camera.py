from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.models.camera import CameraIntrinsics

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)


def camera_info(
    store: object, *, d: list[float], model: str = "plumb_bob", w: int = 64, h: int = 48
) -> object:
    types = store.types  # type: ignore[attr-defined]
    header = (
        types["std_msgs/msg/Header"](
            seq=0, stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="cam"
        )
        if store is ROS1
        else types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="cam"
        )
    )
    k = np.array([50.0, 0, 31.7, 0, 51.0, 23.2, 0, 0, 1])
    fields = {"D": np.array(d), "K": k, "R": np.eye(3).ravel(), "P": np.zeros(12)}
    if store is ROS2:
        fields = {key.lower(): value for key, value in fields.items()}
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types["sensor_msgs/msg/CameraInfo"](
        header=header, height=h, width=w, distortion_model=model, binning_x=0, binning_y=0, roi=roi, **fields
    )


@pytest.mark.parametrize("store", [ROS1, ROS2], ids=["ros1", "ros2"])
def test_reads_ros1_and_ros2_field_names(store: object) -> None:
    cam = CameraIntrinsics.from_camera_info(camera_info(store, d=[0.0] * 5), "f: /info")
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.frame_id) == (50.0, 51.0, 31.7, 23.2, "cam")
    assert cam.colmap_model() == ("PINHOLE", [50.0, 51.0, 32.2, 23.7])


def test_principal_point_pixel_backprojects_onto_the_axis() -> None:
    cam = CameraIntrinsics(64, 48, 50.0, 50.0, 31.0, 23.0, "plumb_bob", (0.0,) * 5, "cam")
    # Pixel (31, 23) is the principal point in ROS convention: its ray is the optical axis.
    np.testing.assert_allclose(cam.rays[23, 31], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(cam.rays[23, 41], [10 / 50.0, 0.0, 1.0], atol=1e-12)


def test_backproject_matches_pinhole_formula() -> None:
    cam = CameraIntrinsics(8, 6, 5.0, 6.0, 3.5, 2.5, "plumb_bob", (), "cam")
    depth = np.full((6, 8), 0.4)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    points = cam.backproject(depth)
    assert points.shape == (46, 3)
    v, u = np.mgrid[0:6, 0:8]
    expected = np.stack([(u - 3.5) / 5.0 * 0.4, (v - 2.5) / 6.0 * 0.4, np.full(u.shape, 0.4)], -1)
    mask = np.isfinite(depth) & (depth > 0)
    np.testing.assert_allclose(points, expected[mask], atol=1e-12)


def test_distortion_maps_to_full_opencv_and_undistorts() -> None:
    d = [-0.05, 0.01, 0.001, -0.002, 0.003]
    cam = CameraIntrinsics.from_camera_info(camera_info(ROS2, d=d), "f: /info")
    model, params = cam.colmap_model()
    assert model == "FULL_OPENCV" and params[4:9] == d and params[9:] == [0.0, 0.0, 0.0]
    # Re-projecting the back-projected ray through pycolmap gives the pixel centre back.
    ray = cam.rays[5, 60]
    uv = np.asarray(cam.colmap_camera().img_from_cam(ray[None, :]))[0]
    np.testing.assert_allclose(uv, [60.5, 5.5], atol=1e-6)


def test_rational_and_fisheye_models() -> None:
    rational = CameraIntrinsics(
        8, 6, 5, 5, 3, 2, "rational_polynomial", tuple(0.01 * i for i in range(1, 9)), "c"
    )
    assert rational.colmap_model()[0] == "FULL_OPENCV"
    fisheye = CameraIntrinsics(8, 6, 5, 5, 3, 2, "equidistant", (0.1, 0.01, 0.0, 0.0), "c")
    assert fisheye.colmap_model()[0] == "OPENCV_FISHEYE"


def test_unsupported_distortion_is_a_clear_error() -> None:
    with pytest.raises(RecordingContentError, match=r"distortion model 'fancy' with 3 .* not supported"):
        CameraIntrinsics.from_camera_info(camera_info(ROS2, d=[0.1, 0.2, 0.3], model="fancy"), "f: /info")


def test_zero_focal_length_is_rejected() -> None:
    msg = camera_info(ROS2, d=[], w=0)
    with pytest.raises(RecordingContentError, match=r"^f: /info: camera_info has size 0x48"):
        CameraIntrinsics.from_camera_info(msg, "f: /info")


def test_non_finite_k_is_rejected() -> None:
    msg = camera_info(ROS2, d=[])
    msg.k[4] = np.nan  # type: ignore[attr-defined]
    with pytest.raises(RecordingContentError, match=r"^f: /info: camera_info K .* holds a non-finite number"):
        CameraIntrinsics.from_camera_info(msg, "f: /info")
