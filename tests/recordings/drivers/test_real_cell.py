"""The real drivers against stand-ins that behave like pyrealsense2 2.59 and abb-robot-client 0.4.0.

Each test pins one of the things a real cell does and the simpler fakes did not: a camera that
streams until stopped, a stock D415 whose depth units are read-only, a clock domain that switches to
global time after a few frames, EGM packets with the controller's own clock and millisecond jitter,
an RWS call that hangs, an operation mode other than AUTO, and a clean end of EGM.
"""

from __future__ import annotations

import json
import socket
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hardware_fakes import FakeController, FakeDevice, FakeRealSense

from cellscan.recordings.drivers import abb as abb_mod
from cellscan.recordings.drivers import capture as capture_mod
from cellscan.recordings.drivers import realsense as realsense_mod
from cellscan.recordings.drivers.abb import AbbConfig, AbbRobot
from cellscan.recordings.drivers.abb_rapid import rapid_module
from cellscan.recordings.drivers.base import CameraDriver, DepthFrame
from cellscan.recordings.drivers.capture import CLOCKS_TOPIC, CaptureSettings, CaptureStats, capture
from cellscan.recordings.drivers.check import check_cell
from cellscan.recordings.drivers.clocks import (
    HOST_MONOTONIC,
    ClockInfo,
    DeviceClockMapper,
    check_clocks,
    percentile_spread,
)
from cellscan.recordings.drivers.errors import DriverError
from cellscan.recordings.drivers.realsense import (
    MID_EXPOSURE,
    READOUT_START,
    RealSenseCamera,
    RealSenseConfig,
)
from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.writer import RecordingWriter
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory
from cellscan.stages.ingest import IngestSettings, ingest
from cellscan.stages.ingest.errors import IngestError

URL = "http://10.0.0.20"
START_DEG = [10.0, 20.0, -30.0, 0.0, 45.0, 90.0]
NAMES = RobotModel.builtin().joint_names


def _one_line(exc: pytest.ExceptionInfo[Exception]) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


def _camera(monkeypatch: pytest.MonkeyPatch, fake: FakeRealSense, **config: Any) -> RealSenseCamera:
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    return RealSenseCamera(RealSenseConfig(**config))


def _robot(monkeypatch: pytest.MonkeyPatch, controller: FakeController, **config: Any) -> AbbRobot:
    controller.install(monkeypatch)
    monkeypatch.setattr(abb_mod, "_check_reachable", lambda url, timeout_s: None)  # no controller to probe
    return AbbRobot(AbbConfig(rws_url=URL, **config), clock=controller.host_ns)


def _trajectory(speed_rad_s: float = 0.2, duration_s: float = 0.3) -> JointTrajectory:
    q0 = np.deg2rad(START_DEG)
    q1 = q0 + np.array([speed_rad_s, -speed_rad_s, 0.0, 0.0, 0.0, 0.0]) * duration_s
    return JointTrajectory(NAMES, np.array([0.0, duration_s]), np.array([q0, q1]))


# ==================================================================================================
# RealSense: a stock D415, options, and the clock domain


def test_the_fake_refuses_what_librealsense_refuses() -> None:
    sensor = FakeDevice("111").first_depth_sensor()
    assert sensor.is_option_read_only("depth_units")
    with pytest.raises(RuntimeError, match="This option is read-only!"):
        sensor.set_option("depth_units", 0.0001)
    with pytest.raises(RuntimeError, match="out of range"):
        sensor.set_option("laser_power", 400.0)


def test_a_stock_d415_starts_and_keeps_its_read_only_depth_units(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeRealSense([FakeDevice("111")])
    with _camera(monkeypatch, fake) as camera:
        assert camera.depth_unit_m == 0.001  # type: ignore[attr-defined]
    writes = fake.devices[0].sensor.writes
    assert [name for name, _ in writes] == [
        "visual_preset",
        "enable_auto_exposure",
        "exposure",
        "laser_power",
        "emitter_enabled",
        "global_time_enabled",
    ]
    assert writes[0] == ("visual_preset", 3.0)  # rs400_visual_preset.high_accuracy
    assert dict(writes)["exposure"] == 8000.0 and dict(writes)["laser_power"] == 360.0


def test_read_only_depth_units_refuse_another_unit(monkeypatch: pytest.MonkeyPatch) -> None:
    camera = _camera(monkeypatch, FakeRealSense([FakeDevice("111")]), depth_unit_m=0.0001)
    with pytest.raises(DriverError) as exc:
        camera.start()
    assert _one_line(exc) == (
        "RealSense 111: depth_units is read-only on this camera (advanced mode off, or firmware before "
        "5.6.3.0) and reads 0.001 m; requested 0.0001 m: enable advanced mode or request 0.001"
    )


def test_advanced_mode_sets_the_depth_units(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeRealSense([FakeDevice("111", advanced=True)])
    with _camera(monkeypatch, fake, depth_unit_m=0.0001, disparity_shift=64) as camera:
        assert camera.depth_unit_m == 0.0001  # type: ignore[attr-defined]
    assert ("depth_units", 0.0001) in fake.devices[0].sensor.writes
    assert ("disparity_shift", 64) in fake.calls


def test_an_option_outside_the_camera_range_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    camera = _camera(monkeypatch, FakeRealSense([FakeDevice("111")]), laser_power_mw=400.0)
    with pytest.raises(DriverError) as exc:
        camera.start()
    assert _one_line(exc) == "RealSense 111: laser_power 400 is outside the camera's range 0 to 360"


def test_start_waits_for_global_time_and_measures_the_lag(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeRealSense([FakeDevice("111")], switch_after=4)
    camera = _camera(monkeypatch, fake)
    with camera:
        assert camera.timestamp_domain == "global_time"
        info = camera.clock_info
        frame = next(iter(camera.frames()))
    assert camera._clock.warmup_frames == 4
    assert camera._clock.stamp_point == MID_EXPOSURE
    assert info.timebase == HOST_MONOTONIC and info.samples == realsense_mod.CLOCK_CHECK_FRAMES
    assert info.latency_ns is not None and info.latency_ns > 0  # stamps precede arrival
    assert "mid-exposure (sensor_timestamp metadata)" in info.source
    assert frame.stamp_ns > 0


def test_a_camera_that_never_reaches_global_time_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(realsense_mod, "GLOBAL_TIME_WAIT_S", 0.05)
    fake = FakeRealSense([FakeDevice("111")], switch_after=10**9)
    camera = _camera(monkeypatch, fake)
    with pytest.raises(DriverError) as exc:
        camera.start()
    assert _one_line(exc).startswith("RealSense 111: frames stayed on hardware_clock for 0.05 s (")
    assert _one_line(exc).endswith(
        "camera stamps cannot be related to the robot's; update the firmware and librealsense"
    )
    assert fake.calls[-1] == ("stop",)  # the stream is not left running


def test_without_metadata_a_fixed_exposure_stamps_the_readout(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeRealSense([FakeDevice("111")], metadata=False)
    with _camera(monkeypatch, fake, exposure_us=5000.0) as camera:
        assert camera._clock.stamp_point == READOUT_START  # type: ignore[attr-defined]
        assert "start of readout at a fixed exposure of 5000 us" in camera.clock_info.source
    camera = _camera(monkeypatch, FakeRealSense([FakeDevice("111")], metadata=False), exposure_us=None)
    with pytest.raises(DriverError, match="auto-exposure is on"):
        camera.start()


def test_the_camera_streams_until_stopped_from_another_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    camera = _camera(monkeypatch, FakeRealSense([FakeDevice("111")]))
    camera.start()
    seen: list[int] = []

    def read() -> None:
        for frame in camera.frames():
            seen.append(frame.sequence)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while len(seen) < 5:
        reader.join(0.01)
    camera.stop()
    reader.join(5.0)
    assert not reader.is_alive()


# ==================================================================================================
# ABB: controller state, RWS timeouts, the EGM clock, a clean stop


def test_abb_unreachable_controller(monkeypatch: pytest.MonkeyPatch) -> None:
    FakeController(START_DEG).install(monkeypatch)

    def refuse(address: tuple[str, int], timeout: float) -> None:
        raise ConnectionRefusedError(111, "Connection refused")

    monkeypatch.setattr(socket, "create_connection", refuse)
    with pytest.raises(DriverError) as exc:
        AbbRobot(AbbConfig(rws_url=URL)).start()
    assert _one_line(exc) == (
        f"abb: controller at {URL} is not reachable (ConnectionRefusedError: [Errno 111] Connection refused); "
        "check the Ethernet link to the controller (its WAN port, as abb-robot-client recommends) and rws_url"
    )


@pytest.mark.parametrize(
    ("state", "message"),
    [
        (
            {"ctrl_state": "motoroff"},
            f"abb: controller at {URL} is in state 'motoroff'; switch the motors on",
        ),
        (
            {"opmode": "MANR"},
            f"abb: controller at {URL} is in operation mode MANR; expected AUTO (manual reduced speed caps the "
            "TCP at 250 mm/s, so EGM would lag the trajectory, and RWS may not write RAPID variables): turn the "
            "mode key to AUTO",
        ),
        (
            {"exec_state": "stopped"},
            f"abb: RAPID on {URL} is 'stopped'; start the cellscan EGM module (capture --write-rapid)",
        ),
    ],
)
def test_abb_controller_state(monkeypatch: pytest.MonkeyPatch, state: dict[str, str], message: str) -> None:
    with pytest.raises(DriverError) as exc:
        _robot(monkeypatch, FakeController(START_DEG, **state)).start()  # type: ignore[arg-type]
    assert _one_line(exc) == message


def test_abb_needs_the_rapid_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DriverError) as exc:
        _robot(monkeypatch, FakeController(START_DEG, has_flag=False)).start()
    assert _one_line(exc).startswith("abb: RAPID has no PERS bool T_ROB1/cellscan_egm_run (abb: RWS read of ")
    assert _one_line(exc).endswith(
        "load the module written by `cellscan capture --write-rapid` into that task"
    )


def test_a_hanging_rws_call_times_out(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = FakeController(START_DEG, hang="get_operation_mode")
    try:
        with pytest.raises(DriverError) as exc:
            _robot(monkeypatch, controller, rws_timeout_s=0.1).start()
    finally:
        controller.hung.set()
    assert _one_line(exc) == (
        f"abb: RWS operation mode at {URL} did not answer within 0.1 s; is the controller hanging?"
    )


def test_abb_maps_the_controller_clock_and_records_it(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = FakeController(START_DEG)
    with _robot(monkeypatch, controller) as robot:
        info = robot.clock_info
    assert controller.flag is False and controller.stopped_cleanly and controller.closed
    assert info.timebase == HOST_MONOTONIC and info.samples == 50
    assert "feedBack.time" in info.source
    # Host minus controller: 5 s - 7 s, plus the least delay (0.3 ms and some jitter).
    assert info.device_offset_ns is not None
    assert -2_000_000_000 + 300_000 <= info.device_offset_ns < -2_000_000_000 + 600_000
    assert info.spread_ns is not None and 1_000_000 < info.spread_ns <= 3_000_000  # the read jitter


def test_joint_stamps_keep_the_controller_timing_not_the_read_jitter(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = FakeController(START_DEG)
    with _robot(monkeypatch, controller) as robot:
        robot.execute(_trajectory())  # type: ignore[attr-defined]
        states = list(robot.joint_states())  # type: ignore[attr-defined]
    stamps = np.array([s.stamp_ns for s in states])
    assert len(stamps) > 50 and np.all(np.diff(stamps) > 0)
    # Receive times jitter by milliseconds; the mapped stamps step by the controller's 4 ms.
    assert percentile_spread(np.diff(controller.host_times).tolist()) > 2_000_000
    assert percentile_spread(np.diff(stamps).tolist()) < 100_000
    np.testing.assert_allclose(states[-1].positions, _trajectory().positions[-1], atol=1e-12)


def test_the_mapper_follows_drift_and_ignores_jitter() -> None:
    rng = np.random.default_rng(3)
    mapper = DeviceClockMapper(window_ns=1_000_000_000)
    errors = []
    for k in range(5000):  # 20 s at 4 ms; the controller clock runs 50 ppm fast
        true_host = 1_000_000_000 + k * 4_000_000
        device = round(true_host * (1 + 50e-6)) + 123_456_789
        arrival = true_host + 200_000 + int(rng.integers(0, 4_000_000))
        errors.append(mapper.map(device, arrival) - true_host)
    tail = np.array(errors[500:])
    assert np.all(tail >= 150_000) and np.all(tail <= 300_000)  # the least delay, within 0.1 ms


def test_abb_refuses_a_sample_rate_other_than_its_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DriverError) as exc:
        _robot(monkeypatch, FakeController(START_DEG, period_ns=8_000_000)).start()
    assert _one_line(exc) == (
        "abb: EGM packets come every 8.0 ms by the controller clock, but rate_hz 250 expects 4 ms; set "
        "EGMActJoint \\SampleRate:=4 or rate_hz to match"
    )


def test_abb_without_feedback_time_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    with _robot(monkeypatch, FakeController(START_DEG, feedback_time=False)) as robot:
        info = robot.clock_info
    assert info.source == "host receive time of each EGM packet (the packets carry no feedBack.time)"


def test_abb_execute_enforces_the_egm_speed_cap(monkeypatch: pytest.MonkeyPatch) -> None:
    with _robot(monkeypatch, FakeController(START_DEG)) as robot, pytest.raises(DriverError) as exc:
        robot.execute(_trajectory(speed_rad_s=0.5))  # type: ignore[attr-defined]
    assert "above the EGM speed cap 0.3491 rad/s" in _one_line(exc)


def test_abb_reports_egm_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = FakeController(START_DEG)
    robot = _robot(monkeypatch, controller, timeout_s=0.1)
    robot.start()
    try:
        robot.execute(_trajectory(duration_s=50.0, speed_rad_s=0.001))
        controller.silent = True
        with pytest.raises(DriverError) as exc:
            list(robot.joint_states())
        assert _one_line(exc) == "abb: EGM stopped: no packet on UDP port 6510 for 0.1 s"
    finally:
        robot.stop()


def test_the_rapid_module_matches_the_driver(tmp_path: Path) -> None:
    text = rapid_module(_trajectory(), AbbConfig(rws_url=URL))
    assert "CONST jointtarget cellscan_start := [[10.0000,20.0000,-30.0000,0.0000,45.0000,90.0000]," in text
    assert "MoveAbsJ cellscan_start \\NoEOffs, v100, fine, tool0;" in text
    assert "PERS bool cellscan_egm_run := FALSE;" in text
    assert "\\SampleRate:=4 \\MaxSpeedDeviation:=20;" in text
    assert "EGMStop egm_id, EGM_STOP_HOLD;" in text
    assert text.index("MoveAbsJ") < text.index("WaitUntil cellscan_egm_run") < text.index("EGMRunJoint")


# ==================================================================================================
# Capture: it ends with the trajectory, and records both clocks


def test_a_capture_with_a_live_camera_ends_with_the_trajectory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    fake, controller = FakeRealSense([FakeDevice("111")]), FakeController(START_DEG)
    camera, robot = _camera(monkeypatch, fake), _robot(monkeypatch, controller)
    out = tmp_path / "real.mcap"
    result: list[CaptureStats] = []

    def run() -> None:
        with RecordingWriter(out, "mcap-ros2") as writer, camera, robot:
            result.append(
                capture(camera, robot, _trajectory(), writer, RobotModel.builtin(), CaptureSettings())
            )

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(30.0)
    assert not worker.is_alive(), "the capture did not return after the trajectory ended"
    assert result and result[0].frames_written > 0 and result[0].joint_samples > 50
    assert fake.calls.count(("stop",)) == 1 and controller.stopped_cleanly
    with open_recording(out) as rec:
        clocks = [json.loads(m.msg.data) for m in rec.messages([CLOCKS_TOPIC])]
    assert len(clocks) == 1
    assert clocks[0]["camera"]["timebase"] == clocks[0]["robot"]["timebase"] == HOST_MONOTONIC
    assert clocks[0]["robot"]["device_offset_ns"] is not None and clocks[0]["camera"]["latency_ns"] > 0


class _StuckCamera(CameraDriver):
    """A camera whose stop() does not end its frames (a broken driver)."""

    def __init__(self) -> None:
        self.release = threading.Event()

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(4, 3, 2.0, 2.0, 1.5, 1.0, "plumb_bob", (0.0,) * 5, "cam")

    @property
    def depth_unit_m(self) -> float:
        return 0.001

    @property
    def clock_info(self) -> ClockInfo:
        return ClockInfo(timebase=HOST_MONOTONIC, source="test")

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def frames(self) -> Any:
        yield DepthFrame(5_000_000_000, np.ones((3, 4), np.uint16), 0)
        self.release.wait(30.0)


def test_a_camera_that_does_not_stop_fails_the_capture(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(capture_mod, "CAMERA_STOP_TIMEOUT_S", 0.1)
    camera, robot = _StuckCamera(), _robot(monkeypatch, FakeController(START_DEG))
    try:
        with (
            RecordingWriter(tmp_path / "x.mcap", "mcap-ros2") as writer,
            robot,
            pytest.raises(DriverError) as exc,
        ):
            capture(camera, robot, _trajectory(), writer, RobotModel.builtin())
    finally:
        camera.release.set()
    assert _one_line(exc) == (
        "capture: the camera kept streaming 0.1 s after it was stopped at the end of the trajectory; its "
        "driver's stop() must end frames()"
    )


def test_clocks_that_cannot_be_related_are_refused() -> None:
    camera = ClockInfo(timebase="camera_hardware_clock", source="D415 boot clock")
    robot = ClockInfo(timebase=HOST_MONOTONIC, source="EGM")
    with pytest.raises(DriverError) as exc:
        check_clocks(camera, robot)
    assert _one_line(exc) == (
        "clocks: camera stamps count camera_hardware_clock (D415 boot clock) but joint states count "
        "host_monotonic (EGM); the two cannot be related, so no frame could be posed"
    )
    with pytest.raises(DriverError, match=r"lie 3\.0 ms after their arrival"):
        check_clocks(ClockInfo(HOST_MONOTONIC, "cam", 10, -3_000_000, 1_000), robot)


def test_ingest_refuses_a_recording_whose_clocks_cannot_be_related(tmp_path: Path) -> None:
    path = tmp_path / "unrelated.mcap"
    clocks = {"camera": {"timebase": "camera_hardware_clock"}, "robot": {"timebase": HOST_MONOTONIC}}
    with RecordingWriter(path, "mcap-ros2") as writer:
        k = np.array([[2.0, 0.0, 1.5], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]])
        writer.write_camera_info(
            capture_mod.INFO_TOPIC,
            1,
            width=4,
            height=3,
            K=k,
            D=(0.0,) * 5,
            distortion_model="plumb_bob",
            frame_id="c",
        )
        writer.write_depth(capture_mod.DEPTH_TOPIC, 1, np.ones((3, 4), np.uint16), frame_id="c")
        writer.write_joint_state("/joint_states", 1, NAMES, [0.0] * 6)
        writer.write_string(CLOCKS_TOPIC, 2, json.dumps(clocks))
    out = tmp_path / "ingest"
    out.mkdir()
    with pytest.raises(IngestError) as exc:
        ingest(path, IngestSettings(), out)
    assert _one_line(exc) == (
        f"{path}: {CLOCKS_TOPIC}: camera stamps count camera_hardware_clock but joint states count host_monotonic; "
        "the clocks cannot be related, so no frame can be posed (re-capture with both on one clock)"
    )


# ==================================================================================================
# The dry run


def test_check_cell_runs_every_check_without_moving_the_robot(monkeypatch: pytest.MonkeyPatch) -> None:
    fake, controller = FakeRealSense([FakeDevice("111")]), FakeController(START_DEG)
    report = check_cell(_camera(monkeypatch, fake), _robot(monkeypatch, controller), frames=5)
    assert report.lines[0].startswith(
        "camera: RealSenseCamera 111 848x480, fx 594.0 fy 594.0, 1 mm per count"
    )
    assert report.lines[-1] == "clocks: both stamp on host_monotonic; they can be related"
    assert any(
        line.startswith("robot: state motoron, operation_mode AUTO, rapid running") for line in report.lines
    )
    assert controller.packets >= 50 and controller.stopped_cleanly
    assert all(np.allclose(t, START_DEG) for t in controller.targets)  # every target was where the arm stood
