"""Tests of the real hardware drivers' pure logic (cellscan.recordings.drivers.realsense / .abb).

No camera, robot, network or optional library is used: the libraries are replaced in ``sys.modules``
by plain stand-ins (or by ``None``, which makes their import fail), and the pure functions are fed
SimpleNamespace objects shaped like pyrealsense2's and abb_robot_client's.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from factory import ROOT

from cellscan.recordings.drivers.abb import (
    IRB2600_JOINTS,
    AbbConfig,
    AbbRobot,
    check_start,
    deg_to_rad,
    egm_sample,
    order_trajectory,
    rad_to_deg,
    resample_targets,
    validate_trajectory,
)
from cellscan.recordings.drivers.errors import DriverError
from cellscan.recordings.drivers.realsense import (
    FRAME_ID,
    MID_EXPOSURE,
    READOUT_START,
    FrameClock,
    RealSenseCamera,
    RealSenseConfig,
    depth_frame_from,
    depth_from_buffer,
    intrinsics_from_rs,
    readout_lead_us,
    ros_distortion,
)
from cellscan.recordings.errors import RecordingError
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory

URL = "http://10.0.0.20"
_MODEL = RobotModel.builtin()
LIMITS = _MODEL.limits


def _one_line(exc: pytest.ExceptionInfo[DriverError]) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


# ==================================================================================================
# Optional extras


def test_driver_error_is_a_recording_error() -> None:
    assert issubclass(DriverError, RecordingError)


def test_modules_import_without_the_extras() -> None:
    code = (
        "import sys\n"
        "for m in ('pyrealsense2', 'abb_robot_client', 'abb_robot_client.rws', 'abb_robot_client.egm'):\n"
        "    sys.modules[m] = None\n"
        "import cellscan.recordings.drivers.realsense, cellscan.recordings.drivers.abb\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_realsense_without_the_extra_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(DriverError) as exc:
        RealSenseCamera()
    assert _one_line(exc).endswith("install it with: pip install 'cellscan[realsense]'")
    assert _one_line(exc).startswith("pyrealsense2 is not available")


def test_abb_without_the_extra_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("abb_robot_client", "abb_robot_client.rws", "abb_robot_client.egm"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(DriverError) as exc:
        AbbRobot(AbbConfig(rws_url=URL))
    assert _one_line(exc).endswith("install it with: pip install 'cellscan[abb]'")
    assert _one_line(exc).startswith("abb_robot_client.rws is not available")


# ==================================================================================================
# RealSense: configuration


@pytest.mark.parametrize(
    ("width", "height", "fps"),
    [(1280, 720, 30), (848, 480, 60), (848, 480, 90), (640, 480, 90), (640, 480, 6), (1280, 720, 6)],
)
def test_realsense_config_accepts_d415_modes(width: int, height: int, fps: int) -> None:
    assert RealSenseConfig(width=width, height=height, fps=fps).fps == fps


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"width": 1024, "height": 768},
            "realsense: depth mode 1024x768 is not a D415 depth mode; expected 1280x720, 848x480, 640x480",
        ),
        ({"width": 1280, "height": 720, "fps": 60}, "realsense: 1280x720 runs at [6, 15, 30] fps; got 60"),
        ({"fps": 45}, "realsense: 848x480 runs at [6, 15, 30, 60, 90] fps; got 45"),
        (
            {"visual_preset": "accurate"},
            "realsense: visual_preset is 'accurate'; expected one of custom, default, hand, high_accuracy, "
            "high_density, medium_density",
        ),
        ({"exposure_us": 0.0}, "realsense: exposure_us is 0.0; expected a positive exposure"),
        ({"laser_power_mw": -1.0}, "realsense: laser_power_mw is -1.0; expected 0 or more"),
        ({"depth_unit_m": 0.1}, "realsense: depth_unit_m is 0.1; expected 1e-06 to 0.01 m"),
        ({"depth_unit_m": 1e-7}, "realsense: depth_unit_m is 1e-07; expected 1e-06 to 0.01 m"),
        ({"disparity_shift": 512}, "realsense: disparity_shift is 512; expected 0 to 511"),
        ({"disparity_shift": -1}, "realsense: disparity_shift is -1; expected 0 to 511"),
        ({"serial": " "}, "realsense: serial is empty; give the camera's serial number or leave it unset"),
    ],
)
def test_realsense_config_errors(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(DriverError) as exc:
        RealSenseConfig(**kwargs)
    assert _one_line(exc) == message


def test_realsense_preset_must_exist(tmp_path: Path) -> None:
    missing = tmp_path / "missing.json"
    with pytest.raises(DriverError) as exc:
        RealSenseConfig(preset_json=missing)
    assert _one_line(exc) == f"{missing}: cannot read the RealSense preset (FileNotFoundError)"


def test_realsense_preset_must_be_a_json_object(tmp_path: Path) -> None:
    bad, array, good = tmp_path / "bad.json", tmp_path / "array.json", tmp_path / "good.json"
    bad.write_text("{\n  'single quotes'\n}")
    array.write_text("[1, 2]")
    good.write_text(json.dumps({"param-disparityshift": "0"}))
    with pytest.raises(DriverError) as exc:
        RealSenseConfig(preset_json=bad)
    assert _one_line(exc).startswith(f"{bad}: the RealSense preset is not valid JSON (line 2: ")
    with pytest.raises(DriverError) as exc:
        RealSenseConfig(preset_json=array)
    assert _one_line(exc) == f"{array}: the RealSense preset is a JSON list; expected an object"
    assert RealSenseConfig(preset_json=good).preset_json == good


# ==================================================================================================
# RealSense: intrinsics


def _rs_intrinsics(model: Any = "brown_conrady", coeffs: tuple[float, ...] = (0.0,) * 5, **kw: Any) -> Any:
    values = {"width": 1280, "height": 720, "fx": 896.1, "fy": 896.1, "ppx": 637.0, "ppy": 363.9}
    values.update(kw)
    return SimpleNamespace(model=model, coeffs=list(coeffs), **values)


def test_intrinsics_from_rs_d415_depth() -> None:
    intr = intrinsics_from_rs(_rs_intrinsics())
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (
        1280,
        720,
        896.1,
        896.1,
        637.0,
        363.9,
    )
    assert intr.distortion_model == "plumb_bob"
    assert intr.distortion == (0.0,) * 5
    assert intr.frame_id == FRAME_ID == "camera_depth_optical_frame"
    # ROS principal point in, COLMAP's half-pixel convention out.
    assert intr.colmap_model() == ("PINHOLE", [896.1, 896.1, 637.5, 364.4])


def test_intrinsics_from_rs_reads_enum_names() -> None:
    # pyrealsense2 enums carry .name; str() gives "distortion.brown_conrady".
    enum = SimpleNamespace(name="brown_conrady")
    intr = intrinsics_from_rs(_rs_intrinsics(model=enum, coeffs=(0.1, -0.2, 0.001, 0.002, 0.03)))
    assert intr.distortion_model == "plumb_bob"
    assert intr.distortion == (0.1, -0.2, 0.001, 0.002, 0.03)
    name, params = intr.colmap_model()
    assert name == "FULL_OPENCV"
    assert params[4:9] == [0.1, -0.2, 0.001, 0.002, 0.03]


@pytest.mark.parametrize(
    ("model", "coeffs", "expected"),
    [
        ("none", (9.0, 9.0, 9.0, 9.0, 9.0), ("plumb_bob", (0.0,) * 5)),
        ("inverse_brown_conrady", (0.0,) * 5, ("plumb_bob", (0.0,) * 5)),
        ("brown_conrady", (0.1, 0.2, 0.3, 0.4, 0.5), ("plumb_bob", (0.1, 0.2, 0.3, 0.4, 0.5))),
        ("kannala_brandt4", (0.1, 0.2, 0.3, 0.4, 0.0), ("equidistant", (0.1, 0.2, 0.3, 0.4))),
    ],
)
def test_ros_distortion_mapping(
    model: str, coeffs: tuple[float, ...], expected: tuple[str, tuple[float, ...]]
) -> None:
    assert ros_distortion(model, coeffs) == expected


def test_ros_distortion_rejects_inverse_brown_conrady() -> None:
    with pytest.raises(DriverError) as exc:
        ros_distortion("inverse_brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0))
    assert _one_line(exc) == (
        "realsense: depth stream distortion inverse_brown_conrady with coefficients [0.1, 0.0, 0.0, 0.0, 0.0] "
        "is not supported; expected brown_conrady, kannala_brandt4 or zero coefficients"
    )


def test_intrinsics_from_rs_rejects_zero_focal_length() -> None:
    with pytest.raises(DriverError) as exc:
        intrinsics_from_rs(_rs_intrinsics(fx=0.0))
    assert _one_line(exc) == (
        "realsense: depth intrinsics have size 1280x720 and focal length (0.0, 896.1); expected positive values"
    )


# ==================================================================================================
# RealSense: timestamps and frames


def test_global_time_goes_to_the_host_monotonic_clock() -> None:
    clock = FrameClock(lambda: 1_700_000_000_000_000_000, fixed_exposure_us=8000.0)
    # 1.7e12 ms since the epoch on the wall clock, minus the wall-monotonic offset.
    assert clock.to_ns(1_700_000_000_123.5, SimpleNamespace(name="global_time")) == 123_500_000
    assert (clock.domain, clock.stamp_point) == ("global_time", READOUT_START)


def test_hardware_clock_frames_before_global_time_are_warm_up() -> None:
    clock = FrameClock(lambda: 0, fixed_exposure_us=8000.0)
    assert clock.to_ns(1000.0, "hardware_clock") is None
    assert clock.to_ns(1033.0, "hardware_clock") is None
    assert (clock.domain, clock.warmup_frames) == ("hardware_clock", 2)
    assert clock.to_ns(5.0, "global_time") == 5_000_000
    with pytest.raises(DriverError) as exc:
        clock.to_ns(1066.0, "hardware_clock")
    assert _one_line(exc) == "realsense: frame timestamp domain changed from global_time to hardware_clock"


def test_timestamp_domain_errors() -> None:
    with pytest.raises(DriverError) as exc:
        FrameClock(lambda: 0).to_ns(1.0, "system_time")
    assert _one_line(exc).startswith("realsense: frames carry system_time stamps (host arrival time)")
    with pytest.raises(DriverError) as exc:
        FrameClock(lambda: 0).to_ns(1.0, "timestamp_domain.count")
    assert _one_line(exc) == "realsense: unknown frame timestamp domain 'count'"


def test_mid_exposure_comes_from_the_sensor_timestamp_metadata() -> None:
    clock = FrameClock(lambda: 0, fixed_exposure_us=None)
    # Readout starts 4.1 ms after mid-exposure (frame_timestamp - sensor_timestamp, camera clock).
    assert clock.to_ns(2000.0, "global_time", readout_lead_us=4100.0) == 1_995_900_000
    assert clock.stamp_point == MID_EXPOSURE
    with pytest.raises(DriverError) as exc:
        clock.to_ns(2033.0, "global_time", readout_lead_us=None)
    assert _one_line(exc).startswith("realsense: a frame lacks the sensor_timestamp metadata")


def test_auto_exposure_without_metadata_is_refused() -> None:
    with pytest.raises(DriverError) as exc:
        FrameClock(lambda: 0, fixed_exposure_us=None).to_ns(2000.0, "global_time")
    assert _one_line(exc) == (
        "realsense: frames carry no sensor_timestamp metadata and auto-exposure is on, so the stamp (start of "
        "readout) would wander by up to half a frame against mid-exposure; install the metadata support or set "
        "a manual exposure (exposure_us)"
    )


def test_a_wall_clock_step_does_not_move_camera_stamps() -> None:
    # librealsense's global time follows the host wall clock; after an NTP step of +250 ms both the
    # stamps and the wall-minus-monotonic offset move by it, and the monotonic stamp must not.
    offset = [1_700_000_000_000_000_000]
    clock = FrameClock(lambda: offset[0], fixed_exposure_us=8000.0)
    mono = [1_000_000_000, 1_033_000_000, 1_066_000_000]
    before = clock.to_ns((mono[0] + offset[0]) / 1e6, "global_time")
    offset[0] += 250_000_000
    after = [clock.to_ns((m + offset[0]) / 1e6, "global_time") for m in mono[1:]]
    assert [before, *after] == mono
    assert clock.wall_steps_ns == [250_000_000]


def test_readout_lead_reads_both_metadata_values() -> None:
    md = SimpleNamespace(frame_timestamp="ft", sensor_timestamp="st")
    values = {"ft": 10_000, "st": 5_900}
    frame = SimpleNamespace(
        supports_frame_metadata=values.__contains__, get_frame_metadata=values.__getitem__
    )
    assert readout_lead_us(frame, md) == 4100.0
    bare = SimpleNamespace(
        supports_frame_metadata=lambda key: key == "ft", get_frame_metadata=values.__getitem__
    )
    assert readout_lead_us(bare, md) is None


def test_depth_from_buffer_copies_little_endian_counts() -> None:
    values = np.array([[0, 1, 2], [300, 65535, 4]], dtype="<u2")
    buf = bytearray(values.tobytes())
    depth = depth_from_buffer(buf, width=3, height=2)
    buf[:] = bytes(len(buf))  # librealsense recycles frame memory: the array must not see it
    assert depth.dtype == np.uint16
    np.testing.assert_array_equal(depth, values)


def test_depth_from_buffer_drops_row_padding() -> None:
    rows = [np.array([1, 2], "<u2").tobytes() + b"\xff\xff", np.array([3, 4], "<u2").tobytes() + b"\xff\xff"]
    depth = depth_from_buffer(b"".join(rows), width=2, height=2, stride_bytes=6)
    np.testing.assert_array_equal(depth, [[1, 2], [3, 4]])


def test_depth_from_buffer_size_error() -> None:
    with pytest.raises(DriverError) as exc:
        depth_from_buffer(b"\x00" * 10, width=3, height=2)
    assert _one_line(exc) == "realsense: depth buffer has 10 bytes; expected 2 rows of 6 bytes for 3x2 z16"


def _rs_frame(number: int, ms: float, domain: str = "global_time", width: int = 4, height: int = 3) -> Any:
    data = (np.arange(width * height, dtype="<u2") + number).tobytes()
    return SimpleNamespace(
        get_width=lambda: width,
        get_height=lambda: height,
        get_stride_in_bytes=lambda: 2 * width,
        get_data=lambda: data,
        get_timestamp=lambda: ms,
        get_frame_timestamp_domain=lambda: SimpleNamespace(name=domain),
        get_frame_number=lambda: number,
    )


def test_depth_frame_from_a_frame_object() -> None:
    clock = FrameClock(lambda: 1_000_000_000, fixed_exposure_us=8000.0)
    assert depth_frame_from(_rs_frame(41, 1999.0, "hardware_clock"), clock) is None
    frame = depth_frame_from(_rs_frame(42, 2000.25), clock)
    assert frame is not None
    assert frame.sequence == 42
    assert frame.stamp_ns == 2_000_250_000 - 1_000_000_000
    np.testing.assert_array_equal(frame.depth, np.arange(12).reshape(3, 4) + 42)


# ==================================================================================================
# ABB: configuration, units, stamping


def test_abb_config_defaults() -> None:
    config = AbbConfig(rws_url=URL)
    assert config.joint_names == IRB2600_JOINTS == _MODEL.joint_names
    assert (config.egm_port, config.rate_hz, config.max_speed_deg_s) == (6510, 250.0, 20.0)
    assert config.operation_modes == ("AUTO",)
    assert "robotics" not in repr(config)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"rws_url": "192.168.125.1"},
            "abb: rws_url is '192.168.125.1'; expected http://<controller address>",
        ),
        (
            {"rws_url": "http://192.168.125.1"},
            "abb: rws_url http://192.168.125.1 is the IRC5 service port; abb-robot-client requires the WAN "
            "port: give the address configured on the controller's WAN port",
        ),
        ({"egm_port": 0}, "abb: egm_port is 0; expected 1 to 65535"),
        (
            {"rate_hz": 200.0},
            "abb: rate_hz is 200.0, a period of 5 ms; expected a multiple of the 4 ms EGM cycle "
            "(250, 125, 83.33... Hz)",
        ),
        ({"rws_timeout_s": 0.0}, "abb: rws_timeout_s is 0.0; expected a positive number"),
        ({"clock_sync_packets": 1}, "abb: clock_sync_packets is 1; expected at least 2"),
        ({"rate_hz": 500.0}, "abb: rate_hz is 500.0; expected above 0 and at most 250.0"),
        ({"rate_hz": 0.0}, "abb: rate_hz is 0.0; expected above 0 and at most 250.0"),
        (
            {"joint_names": ("a", "b", "c", "d", "e")},
            "abb: joint_names are ['a', 'b', 'c', 'd', 'e']; expected six distinct names (axes 1-6)",
        ),
        ({"timeout_s": 0.0}, "abb: timeout_s is 0.0; expected a positive number"),
        ({"settle_s": -1.0}, "abb: settle_s is -1.0; expected a positive number"),
    ],
)
def test_abb_config_errors(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(DriverError) as exc:
        AbbConfig(**{"rws_url": URL, **kwargs})
    assert _one_line(exc) == message


def test_deg_rad_conversion() -> None:
    np.testing.assert_allclose(deg_to_rad([180.0, -90.0, 0.0]), [math.pi, -math.pi / 2, 0.0])
    np.testing.assert_allclose(rad_to_deg([math.pi, 1.0]), [180.0, 180.0 / math.pi])
    q = np.array([0.1, -2.705, 1.309, 6.981, -2.094, 3.0])
    np.testing.assert_allclose(deg_to_rad(rad_to_deg(q)), q, rtol=0, atol=1e-15)


def test_egm_sample_stamps_and_converts() -> None:
    sample = egm_sample(np.array([90.0, 0.0, -45.0, 0.0, 30.0, 180.0]), 123_456_789, IRB2600_JOINTS)
    assert sample.stamp_ns == 123_456_789
    np.testing.assert_allclose(sample.positions, [math.pi / 2, 0.0, -math.pi / 4, 0.0, math.pi / 6, math.pi])


def test_egm_sample_errors() -> None:
    with pytest.raises(DriverError) as exc:
        egm_sample(None, 0, IRB2600_JOINTS)
    assert _one_line(exc) == "abb: EGM packet carries no joint feedback; the RAPID side must use EGMActJoint"
    with pytest.raises(DriverError) as exc:
        egm_sample([0.0] * 7, 0, IRB2600_JOINTS)
    assert _one_line(exc) == "abb: EGM feedback has 7 joint angles; expected 6"


# ==================================================================================================
# ABB: trajectory validation


def _trajectory(
    rows: list[list[float]], t: list[float], names: tuple[str, ...] = IRB2600_JOINTS
) -> JointTrajectory:
    return JointTrajectory(names, np.array(t, dtype=float), np.array(rows, dtype=float))


def test_validate_trajectory_reorders_columns() -> None:
    names = ("joint_6", "joint_5", "joint_4", "joint_3", "joint_2", "joint_1")
    traj = _trajectory(
        [[0.6, 0.5, 0.4, 0.3, 0.2, 0.1], [0.6, 0.5, 0.4, 0.3, 0.2, 0.1]], [0.0, 1.0], names=names
    )
    ordered = validate_trajectory(traj, LIMITS, IRB2600_JOINTS)
    assert ordered.joint_names == IRB2600_JOINTS
    np.testing.assert_allclose(ordered.positions[0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6])


def test_validate_trajectory_names() -> None:
    names = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "wrist_6")
    with pytest.raises(DriverError) as exc:
        order_trajectory(_trajectory([[0.0] * 6, [0.0] * 6], [0, 1], names=names), IRB2600_JOINTS)
    assert _one_line(exc) == (
        f"trajectory: joint names {list(names)} do not match the robot's {list(IRB2600_JOINTS)}; "
        "missing ['joint_6'], unexpected ['wrist_6']"
    )
    with pytest.raises(DriverError) as exc:
        validate_trajectory(
            _trajectory([[0.0] * 6, [0.0] * 6], [0, 1]), {"joint_1": LIMITS["joint_1"]}, IRB2600_JOINTS
        )
    assert _one_line(exc) == (
        "trajectory: the robot model has no limits for joints ['joint_2', 'joint_3', 'joint_4', 'joint_5', 'joint_6']"
    )


def test_validate_trajectory_position_limit() -> None:
    rows = [[0.0] * 6, [0.0, 1.7, 0.0, 0.0, 0.0, 0.0], [0.0] * 6]
    with pytest.raises(DriverError) as exc:
        validate_trajectory(_trajectory(rows, [0.0, 1.0, 2.0]), LIMITS, IRB2600_JOINTS)
    assert _one_line(exc) == (
        "trajectory: joint_2 at t=1.000 s is 1.7000 rad, outside its limits [-2.7050, 1.6580] rad"
    )


def test_validate_trajectory_velocity_limit() -> None:
    # joint_4 moves 0.7 rad in 0.1 s = 7 rad/s > 6.283 rad/s.
    rows = [[0.0] * 6, [0.0] * 6, [0.0, 0.0, 0.0, 0.7, 0.0, 0.0]]
    with pytest.raises(DriverError) as exc:
        validate_trajectory(_trajectory(rows, [0.0, 0.5, 0.6]), LIMITS, IRB2600_JOINTS)
    assert _one_line(exc) == (
        "trajectory: joint_4 between t=0.500 s and t=0.600 s moves at 7.0000 rad/s, "
        "above its velocity limit 6.2830 rad/s"
    )


def test_validate_trajectory_reports_the_earliest_violation() -> None:
    # joint_6 is too fast from t=0; joint_1 leaves its range only at t=2.
    rows = [[0.0] * 6, [0.0, 0.0, 0.0, 0.0, 0.0, 9.0], [3.2, 0.0, 0.0, 0.0, 0.0, 9.0]]
    with pytest.raises(DriverError) as exc:
        validate_trajectory(_trajectory(rows, [0.0, 1.0, 2.0]), LIMITS, IRB2600_JOINTS)
    assert _one_line(exc).startswith(
        "trajectory: joint_6 between t=0.000 s and t=1.000 s moves at 9.0000 rad/s"
    )


def test_validate_trajectory_accepts_the_exact_limits() -> None:
    limit = LIMITS["joint_1"]
    rows = [[limit.lower, 0, 0, 0, 0, 0], [limit.lower + limit.velocity * 0.5, 0, 0, 0, 0, 0]]
    validate_trajectory(_trajectory(rows, [0.0, 0.5]), LIMITS, IRB2600_JOINTS)


def test_validate_trajectory_enforces_the_egm_speed_cap() -> None:
    # 0.5 rad/s on joint_1 is within its URDF limit (3.054 rad/s) but above 20 deg/s = 0.349 rad/s.
    rows = [[0.0] * 6, [0.5, 0, 0, 0, 0, 0]]
    traj = _trajectory(rows, [0.0, 1.0])
    validate_trajectory(traj, LIMITS, IRB2600_JOINTS)
    with pytest.raises(DriverError) as exc:
        validate_trajectory(traj, LIMITS, IRB2600_JOINTS, max_speed_rad_s=math.radians(20.0))
    assert _one_line(exc) == (
        "trajectory: joint_1 between t=0.000 s and t=1.000 s moves at 0.5000 rad/s, above the EGM speed cap "
        "0.3491 rad/s (EGMActJoint \\MaxSpeedDeviation:=20 deg/s; raise it there and in max_speed_deg_s "
        "together, or slow the trajectory)"
    )


def test_check_start() -> None:
    current = np.zeros(6)
    check_start(np.full(6, 0.005), current, IRB2600_JOINTS, 0.01)
    with pytest.raises(DriverError) as exc:
        check_start(np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0]), current, IRB2600_JOINTS, 0.01)
    assert _one_line(exc) == (
        "trajectory: joint_3 starts at 0.3000 rad but the arm is at 0.0000 rad (0.3000 rad apart, "
        "tolerance 0.0100 rad); move the arm to the start first"
    )


# ==================================================================================================
# ABB: resampling


def test_resample_targets_at_rate() -> None:
    traj = _trajectory([[0.0] * 6, [0.5] + [0.0] * 5, [0.5] + [0.25] * 5], [2.0, 3.0, 3.5])
    plan = resample_targets(traj, 250.0)
    assert len(plan.t_s) == 376  # 1.5 s at 4 ms, both ends included
    np.testing.assert_allclose(plan.t_s[:3], [0.0, 0.004, 0.008])
    assert plan.duration_s == pytest.approx(1.5)
    np.testing.assert_allclose(plan.positions, traj.at(2.0 + plan.t_s))
    np.testing.assert_allclose(plan.velocities[10], [0.5, 0, 0, 0, 0, 0])  # first segment
    np.testing.assert_allclose(plan.velocities[300], [0.0] + [0.5] * 5)  # second segment
    np.testing.assert_array_equal(plan.velocities[-1], np.zeros(6))  # stop at the end


def test_resample_targets_keeps_an_odd_end() -> None:
    traj = _trajectory([[0.0] * 6, [0.1] * 6], [0.0, 0.01])
    plan = resample_targets(traj, 250.0)
    np.testing.assert_allclose(plan.t_s, [0.0, 0.004, 0.008, 0.01])
    np.testing.assert_allclose(plan.positions[-1], np.full(6, 0.1))


def test_plan_index_at() -> None:
    plan = resample_targets(_trajectory([[0.0] * 6, [0.1] * 6], [0.0, 0.01]), 250.0)
    assert [plan.index_at(t) for t in (-1.0, 0.0, 0.0039, 0.004, 0.0095, 0.01, 5.0)] == [0, 0, 0, 1, 2, 3, 3]
