"""Tests of the real hardware drivers' pure logic (cellscan.recordings.drivers.realsense / .abb).

No camera, robot, network or optional library is used: the libraries are replaced in ``sys.modules``
by plain stand-ins (or by ``None``, which makes their import fail), and the pure functions are fed
SimpleNamespace objects shaped like pyrealsense2's and abb_robot_client's.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from factory import ROOT

from cellscan.recordings.drivers import abb as abb_mod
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
    HARDWARE_CLOCK_WRAP_MS,
    FrameClock,
    RealSenseCamera,
    RealSenseConfig,
    depth_frame_from,
    depth_from_buffer,
    intrinsics_from_rs,
    ros_distortion,
)
from cellscan.recordings.errors import RecordingError
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory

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
        AbbRobot()
    assert _one_line(exc).endswith("install it with: pip install 'cellscan[abb]'")
    assert _one_line(exc).startswith("abb_robot_client.rws is not available")


# ==================================================================================================
# RealSense: configuration


@pytest.mark.parametrize(
    ("width", "height", "fps"), [(1280, 720, 30), (848, 480, 60), (640, 480, 6), (1280, 720, 6)]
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
        ({"fps": 90}, "realsense: 848x480 runs at [6, 15, 30, 60] fps; got 90"),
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
    clock = FrameClock(wall_minus_monotonic_ns=1_700_000_000_000_000_000)
    # 1.7e12 ms since the epoch on the wall clock, minus the wall-monotonic offset.
    assert clock.to_ns(1_700_000_000_123.5, SimpleNamespace(name="global_time")) == 123_500_000
    assert clock.domain == "global_time"


def test_hardware_clock_is_unwrapped() -> None:
    clock = FrameClock(wall_minus_monotonic_ns=123)  # not used for the camera clock
    assert clock.to_ns(1000.0, "hardware_clock") == 1_000_000_000
    before_wrap = HARDWARE_CLOCK_WRAP_MS - 10.0
    assert clock.to_ns(before_wrap, "hardware_clock") == round(before_wrap * 1e6)
    # The 32-bit microsecond counter wrapped: 5 ms after it, not 71 minutes before.
    assert clock.to_ns(5.0, "hardware_clock") == round((HARDWARE_CLOCK_WRAP_MS + 5.0) * 1e6)
    assert clock.to_ns(33.0, "hardware_clock") == round((HARDWARE_CLOCK_WRAP_MS + 33.0) * 1e6)


def test_timestamp_domain_errors() -> None:
    clock = FrameClock(0)
    clock.to_ns(1.0, "global_time")
    with pytest.raises(DriverError) as exc:
        clock.to_ns(2.0, "hardware_clock")
    assert _one_line(exc) == "realsense: frame timestamp domain changed from global_time to hardware_clock"
    with pytest.raises(DriverError) as exc:
        FrameClock(0).to_ns(1.0, "system_time")
    assert _one_line(exc).startswith("realsense: frames carry system_time stamps (host arrival time)")
    with pytest.raises(DriverError) as exc:
        FrameClock(0).to_ns(1.0, "timestamp_domain.count")
    assert _one_line(exc) == "realsense: unknown frame timestamp domain 'count'"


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
    frame = depth_frame_from(_rs_frame(42, 2000.25), FrameClock(wall_minus_monotonic_ns=1_000_000_000))
    assert frame.sequence == 42
    assert frame.stamp_ns == 2_000_250_000 - 1_000_000_000
    np.testing.assert_array_equal(frame.depth, np.arange(12).reshape(3, 4) + 42)


# ==================================================================================================
# RealSense: the driver against a stand-in library (checks the wiring, not the hardware)


class _FakeRealSense:
    """The pieces of pyrealsense2 the driver touches, recording what it asked for."""

    def __init__(self, devices: list[Any]) -> None:
        self.calls: list[tuple[Any, ...]] = []
        self.stream = SimpleNamespace(depth="depth")
        self.format = SimpleNamespace(z16="z16")
        self.option = SimpleNamespace(depth_units="depth_units", global_time_enabled="global_time_enabled")
        self.camera_info = SimpleNamespace(serial_number="serial", usb_type_descriptor="usb")
        self._devices = devices
        self.frames: list[Any] = []

    def context(self) -> Any:
        return SimpleNamespace(query_devices=lambda: self._devices)

    def rs400_advanced_mode(self, device: Any) -> Any:
        table = SimpleNamespace(disparityShift=0)
        return SimpleNamespace(
            is_enabled=lambda: device.advanced,
            load_json=lambda text: self.calls.append(("load_json", json.loads(text))),
            get_depth_table=lambda: table,
            set_depth_table=lambda t: self.calls.append(("disparity_shift", t.disparityShift)),
        )

    def config(self) -> Any:
        return SimpleNamespace(
            enable_device=lambda s: self.calls.append(("enable_device", s)),
            enable_stream=lambda *a: self.calls.append(("enable_stream", *a)),
        )

    def pipeline(self, context: Any) -> Any:
        intr = _rs_intrinsics(width=848, height=480, fx=594.0, fy=594.0, ppx=422.0, ppy=242.0)
        stream = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intr))
        profile = SimpleNamespace(get_stream=lambda kind: stream)

        def wait(timeout_ms: int) -> tuple[bool, Any]:
            if not self.frames:
                return False, None
            frame = self.frames.pop(0)
            return True, SimpleNamespace(get_depth_frame=lambda: frame)

        return SimpleNamespace(
            start=lambda cfg: profile,
            stop=lambda: self.calls.append(("stop",)),
            try_wait_for_frames=wait,
        )


def _fake_device(fake: _FakeRealSense, serial: str, usb: str = "3.2", advanced: bool = True) -> Any:
    scale = [0.001]

    def set_option(option: str, value: float) -> None:
        fake.calls.append(("set_option", option, value))
        if option == "depth_units":
            scale[0] = value

    sensor = SimpleNamespace(set_option=set_option, get_depth_scale=lambda: scale[0], supports=lambda o: True)
    info = {"serial": serial, "usb": usb}
    return SimpleNamespace(
        get_info=info.__getitem__,
        supports=lambda i: True,
        first_depth_sensor=lambda: sensor,
        advanced=advanced,
    )


def test_realsense_start_without_a_camera(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", _FakeRealSense([]))
    camera = RealSenseCamera()
    with pytest.raises(DriverError) as exc:
        camera.start()
    assert _one_line(exc) == "realsense: no RealSense device found; connect the D415 to a USB 3 port"
    with pytest.raises(DriverError) as exc:
        _ = camera.intrinsics
    assert _one_line(exc) == "realsense: intrinsics are read at start(); start the camera first"
    camera.stop()  # nothing started: still safe


def test_realsense_start_checks_serial_and_usb(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeRealSense([])
    fake._devices = [_fake_device(fake, "111"), _fake_device(fake, "222", usb="2.1")]
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    with pytest.raises(DriverError) as exc:
        RealSenseCamera(RealSenseConfig(serial="333")).start()
    assert _one_line(exc) == "realsense: no RealSense device with serial 333; found ['111', '222']"
    with pytest.raises(DriverError) as exc:
        RealSenseCamera(RealSenseConfig(serial="222")).start()
    assert _one_line(exc) == "RealSense 222: connected over USB 2.1; connect it to a USB 3 port"


def test_realsense_preset_needs_advanced_mode(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    fake = _FakeRealSense([])
    fake._devices = [_fake_device(fake, "111", advanced=False)]
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    with pytest.raises(DriverError) as exc:
        RealSenseCamera(RealSenseConfig(disparity_shift=32)).start()
    assert _one_line(exc).startswith(
        "RealSense 111: advanced mode is off, needed for the preset and disparity shift"
    )


def test_realsense_start_and_frames_wiring(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    preset = tmp_path / "high_accuracy.json"
    preset.write_text(json.dumps({"param-depthunits": "1000"}))
    fake = _FakeRealSense([])
    fake._devices = [_fake_device(fake, "111")]
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    camera = RealSenseCamera(RealSenseConfig(depth_unit_m=0.0001, preset_json=preset, disparity_shift=64))
    with camera:
        assert fake.calls == [
            ("load_json", {"param-depthunits": "1000"}),
            ("disparity_shift", 64),
            ("set_option", "depth_units", 0.0001),  # after the preset, which has its own depth units
            ("set_option", "global_time_enabled", 1.0),
            ("enable_device", "111"),
            ("enable_stream", "depth", 848, 480, "z16", 30),
        ]
        assert camera.depth_unit_m == 0.0001
        assert camera.intrinsics.fx == 594.0
        assert camera.intrinsics.frame_id == FRAME_ID
        fake.frames = [_rs_frame(7, 1000.0), _rs_frame(8, 1033.0)]
        frames = camera.frames()
        assert [next(frames).sequence, next(frames).sequence] == [7, 8]
        with pytest.raises(DriverError) as exc:
            next(frames)
        assert _one_line(exc) == "RealSense 111: no depth frame within 5000 ms; check the USB 3 connection"
        assert camera.timestamp_domain == "global_time"
    camera.stop()
    assert fake.calls.count(("stop",)) == 1


# ==================================================================================================
# ABB: configuration, units, stamping


def test_abb_config_defaults() -> None:
    config = AbbConfig()
    assert config.joint_names == IRB2600_JOINTS == _MODEL.joint_names
    assert (config.rws_url, config.egm_port, config.rate_hz) == ("http://192.168.125.1", 6510, 250.0)
    assert "robotics" not in repr(config)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"rws_url": "192.168.125.1"},
            "abb: rws_url is '192.168.125.1'; expected http://<controller address>",
        ),
        ({"egm_port": 0}, "abb: egm_port is 0; expected 1 to 65535"),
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
        AbbConfig(**kwargs)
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


# ==================================================================================================
# ABB: the driver against stand-in RWS and EGM modules (checks the wiring and the streaming thread)


class _FakeArm:
    """An EGM controller in memory: feedback every 1 ms, perfect tracking of the last target."""

    def __init__(self, start_deg: list[float]) -> None:
        self.deg = np.array(start_deg, dtype=float)
        self.targets: list[np.ndarray] = []
        self.speeds: list[np.ndarray] = []
        self.silent = False
        self.closed = False

    def receive_from_robot(self, timeout: float = 0) -> tuple[bool, Any]:
        time.sleep(0.001)
        if self.silent:
            return False, None
        return True, SimpleNamespace(joint_angles=self.deg.copy(), motors_on=True, rapid_running=True)

    def send_to_robot(self, joint_angles: np.ndarray, speed_ref: np.ndarray | None = None) -> bool:
        self.targets.append(np.asarray(joint_angles, dtype=float))
        self.speeds.append(np.asarray(speed_ref, dtype=float))
        self.deg = self.targets[-1].copy()
        return True

    def close(self) -> None:
        self.closed = True


def _fake_abb(
    monkeypatch: pytest.MonkeyPatch,
    arm: _FakeArm,
    ctrl: str = "motoron",
    rapid: str = "running",
    probe: bool = False,
) -> None:
    class RWS:
        def __init__(self, url: str, user: str, password: str) -> None:
            self.url = url

        def get_controller_state(self) -> str:
            return ctrl

        def get_execution_state(self) -> Any:
            return SimpleNamespace(ctrlexecstate=rapid)

        def get_jointtarget(self) -> Any:
            return SimpleNamespace(robax=arm.deg.copy(), extax=np.zeros(6))

        def close(self) -> None:
            pass

    monkeypatch.setitem(sys.modules, "abb_robot_client.rws", SimpleNamespace(RWS=RWS))
    monkeypatch.setitem(sys.modules, "abb_robot_client.egm", SimpleNamespace(EGM=lambda port: arm))
    if not probe:  # the TCP probe would need a controller
        monkeypatch.setattr(abb_mod, "_check_reachable", lambda url, timeout_s: None)


def test_abb_unreachable_controller(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_abb(monkeypatch, _FakeArm([0.0] * 6), probe=True)

    def refuse(address: tuple[str, int], timeout: float) -> None:
        raise ConnectionRefusedError(111, "Connection refused")

    monkeypatch.setattr(socket, "create_connection", refuse)
    with pytest.raises(DriverError) as exc:
        AbbRobot().start()
    assert _one_line(exc) == (
        "abb: controller at http://192.168.125.1 is not reachable (ConnectionRefusedError: [Errno 111] Connection "
        "refused); check the Ethernet link to the controller (its WAN port, as abb-robot-client recommends) and rws_url"
    )


@pytest.mark.parametrize(
    ("ctrl", "rapid", "message"),
    [
        (
            "motoroff",
            "running",
            "abb: controller at http://192.168.125.1 is in state 'motoroff'; switch the motors on",
        ),
        (
            "motoron",
            "stopped",
            "abb: RAPID on http://192.168.125.1 is 'stopped'; start the EGM joint program",
        ),
    ],
)
def test_abb_controller_state(monkeypatch: pytest.MonkeyPatch, ctrl: str, rapid: str, message: str) -> None:
    _fake_abb(monkeypatch, _FakeArm([0.0] * 6), ctrl=ctrl, rapid=rapid)
    with pytest.raises(DriverError) as exc:
        AbbRobot().start()
    assert _one_line(exc) == message


def test_abb_silent_egm(monkeypatch: pytest.MonkeyPatch) -> None:
    arm = _FakeArm([0.0] * 6)
    arm.silent = True
    _fake_abb(monkeypatch, arm)
    with pytest.raises(DriverError) as exc:
        AbbRobot(AbbConfig(timeout_s=0.05)).start()
    assert _one_line(exc).startswith("abb: no EGM packet on UDP port 6510 within 0.05 s;")
    assert arm.closed


def test_abb_execute_before_start(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_abb(monkeypatch, _FakeArm([0.0] * 6))
    with pytest.raises(DriverError) as exc:
        AbbRobot().execute(_trajectory([[0.0] * 6, [0.0] * 6], [0, 1]))
    assert _one_line(exc) == "abb: execute() needs a started robot; call start() first"


def test_abb_streams_a_trajectory(monkeypatch: pytest.MonkeyPatch) -> None:
    start_deg = [10.0, 20.0, -30.0, 0.0, 45.0, 90.0]
    arm = _FakeArm(start_deg)
    _fake_abb(monkeypatch, arm)
    q0 = np.deg2rad(start_deg)
    q1 = q0 + np.array([0.05, -0.05, 0.05, 0.1, -0.1, 0.2])
    robot = AbbRobot(AbbConfig(settle_s=0.02))
    with robot:
        too_far = _trajectory([list(q0 + 0.5), list(q1)], [0.0, 0.2])
        with pytest.raises(DriverError, match="move the arm to the start first"):
            robot.execute(too_far)
        robot.execute(_trajectory([list(q0), list(q1)], [0.0, 0.2]))
        with pytest.raises(DriverError) as exc:
            robot.execute(_trajectory([list(q1), list(q1)], [0.0, 0.2]))
        assert _one_line(exc) == "abb: a trajectory is still executing; wait for joint_states() to end"
        states = list(robot.joint_states())
    assert len(states) > 20
    stamps = [s.stamp_ns for s in states]
    assert stamps == sorted(stamps)
    assert (stamps[-1] - stamps[0]) / 1e9 == pytest.approx(0.22, abs=0.05)  # 0.2 s plus settling
    np.testing.assert_allclose(states[-1].positions, q1, atol=1e-12)  # radians in, radians out
    np.testing.assert_allclose(arm.targets[-1], np.rad2deg(q1))  # degrees on the wire
    assert any(np.allclose(s, np.rad2deg(q1 - q0) / 0.2) for s in arm.speeds)  # speed refs, deg/s
    assert arm.closed


def test_abb_reports_egm_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    arm = _FakeArm([0.0] * 6)
    _fake_abb(monkeypatch, arm)
    robot = AbbRobot(AbbConfig(timeout_s=0.1))
    robot.start()
    try:
        robot.execute(_trajectory([[0.0] * 6, [0.01] * 6], [0.0, 5.0]))
        threading.Timer(0.05, lambda: setattr(arm, "silent", True)).start()
        with pytest.raises(DriverError) as exc:
            list(robot.joint_states())
        assert _one_line(exc) == "abb: EGM stopped: no packet on UDP port 6510 for 0.1 s"
    finally:
        robot.stop()


def test_abb_joint_states_without_execute(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_abb(monkeypatch, _FakeArm([0.0] * 6))
    robot = AbbRobot()
    with robot:
        assert list(robot.joint_states()) == []


def test_abb_rejects_joints_missing_from_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_abb(monkeypatch, _FakeArm([0.0] * 6))
    config = AbbConfig(joint_names=("j1", "j2", "j3", "j4", "j5", "j6"))
    with pytest.raises(DriverError) as exc:
        AbbRobot(config)
    assert _one_line(exc) == (
        "abb: joints ['j1', 'j2', 'j3', 'j4', 'j5', 'j6'] are not in the robot model (built-in ABB IRB 2600-12/1.65)"
    )
