"""In-memory stand-ins for pyrealsense2 2.59 and abb-robot-client 0.4.0 that refuse what the real ones refuse.

They implement only the calls the drivers make, with the real signatures and behaviour:

- :class:`FakeRealSense` (``sys.modules["pyrealsense2"]``): a D415 whose ``depth_units`` option is
  read-only unless advanced mode is on (librealsense makes it writable only there, firmware 5.6.3.0+);
  ``set_option`` throws ``RuntimeError`` on a read-only, unsupported or out-of-range option, as
  librealsense does; the pipeline streams until ``stop()``; frames report ``hardware_clock`` until the
  global-time helper is ready (``switch_after`` frames), then ``global_time`` stamps on the host wall
  clock, with ``frame_timestamp`` / ``sensor_timestamp`` metadata on the camera clock.
- :class:`FakeController` (``abb_robot_client.rws`` and ``.egm``): RWS calls answer like an IRC5 (or
  hang, for the timeout test); EGM packets flow only while the RAPID flag is TRUE, carry the
  controller's own clock in ``feedBack.time`` and arrive with a host-side delay that jitters by
  milliseconds; lowering the flag sends packets with ``mciState`` STOPPED, then silence.
"""

from __future__ import annotations

import enum
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

# ==================================================================================================
# pyrealsense2


class VisualPreset(enum.IntEnum):
    """``rs.rs400_visual_preset``."""

    custom = 0
    default = 1
    hand = 2
    high_accuracy = 3
    high_density = 4
    medium_density = 5


OPTION_NAMES = (
    "visual_preset",
    "depth_units",
    "enable_auto_exposure",
    "exposure",
    "laser_power",
    "emitter_enabled",
    "global_time_enabled",
)


@dataclass
class FakeOption:
    """One sensor option: value, range and whether the device lets it be written."""

    value: float
    lo: float
    hi: float
    read_only: bool = False


class FakeSensor:
    """``rs.depth_sensor``: the ``rs.options`` interface plus ``get_depth_scale``."""

    def __init__(self, device: FakeDevice) -> None:
        self.device = device
        self.options: dict[str, FakeOption] = {
            "visual_preset": FakeOption(float(VisualPreset.default), 0, 5),
            # Read-only from the factory; writable only in advanced mode (firmware 5.6.3.0 or later).
            "depth_units": FakeOption(0.001, 1e-6, 0.01, read_only=not device.advanced),
            "enable_auto_exposure": FakeOption(1.0, 0, 1),
            "exposure": FakeOption(33000.0, 1, 165000),
            "laser_power": FakeOption(150.0, 0, 360),
            "emitter_enabled": FakeOption(1.0, 0, 2),
            "global_time_enabled": FakeOption(0.0, 0, 1),
        }
        self.writes: list[tuple[str, float]] = []

    def supports(self, option: str) -> bool:
        return option in self.options

    def is_option_read_only(self, option: str) -> bool:
        return self._get(option).read_only

    def get_option_range(self, option: str) -> Any:
        o = self._get(option)
        return SimpleNamespace(min=o.lo, max=o.hi, step=1.0, default=o.value)

    def get_option(self, option: str) -> float:
        return self._get(option).value

    def set_option(self, option: str, value: float) -> None:
        o = self._get(option)
        if o.read_only:
            raise RuntimeError("This option is read-only!")
        if not o.lo <= value <= o.hi:
            raise RuntimeError(f"set_option(id: {option}, value: {value}) failed: value out of range")
        o.value = float(value)
        self.writes.append((option, float(value)))
        if option == "visual_preset" and value == VisualPreset.high_accuracy:
            self.options["laser_power"].value = 150.0  # a preset resets the controls
        if option == "exposure":
            self.options["enable_auto_exposure"].value = 0.0

    def get_depth_scale(self) -> float:
        return self.options["depth_units"].value

    def _get(self, option: str) -> FakeOption:
        if option not in self.options:
            raise RuntimeError(f"object doesn't support option #{option}")
        return self.options[option]


class FakeDevice:
    """``rs.device`` of a D415."""

    def __init__(self, serial: str, usb: str = "3.2", advanced: bool = False) -> None:
        self.serial, self.usb, self.advanced = serial, usb, advanced
        self.sensor = FakeSensor(self)
        self.loaded: list[Any] = []

    def get_info(self, info: str) -> str:
        return {"serial": self.serial, "usb": self.usb}[info]

    def supports(self, info: str) -> bool:
        return True

    def first_depth_sensor(self) -> FakeSensor:
        return self.sensor


class FakeFrame:
    """``rs.depth_frame`` with its timestamp, domain and metadata."""

    def __init__(
        self, number: int, ms: float, domain: str, metadata: dict[str, int], width: int, height: int
    ) -> None:
        self.number, self.ms, self.domain, self.metadata = number, ms, domain, metadata
        self.width, self.height = width, height
        self._data = (np.full(width * height, 400 + number % 100, dtype="<u2")).tobytes()

    def __bool__(self) -> bool:
        return True

    def get_width(self) -> int:
        return self.width

    def get_height(self) -> int:
        return self.height

    def get_stride_in_bytes(self) -> int:
        return 2 * self.width

    def get_data(self) -> bytes:
        return self._data

    def get_timestamp(self) -> float:
        return self.ms

    def get_frame_timestamp_domain(self) -> Any:
        return SimpleNamespace(name=self.domain)

    def get_frame_number(self) -> int:
        return self.number

    def supports_frame_metadata(self, key: str) -> bool:
        return key in self.metadata

    def get_frame_metadata(self, key: str) -> int:
        if key not in self.metadata:
            raise RuntimeError(f"metadata {key} is not available for this frame")
        return self.metadata[key]


class FakePipeline:
    """``rs.pipeline``: streams depth frames until ``stop()``, like a live camera."""

    def __init__(self, fake: FakeRealSense) -> None:
        self.fake = fake
        self.running = False
        self.count = 0
        self.lock = threading.Lock()

    def start(self, config: Any) -> Any:
        intr = SimpleNamespace(
            width=848,
            height=480,
            fx=594.0,
            fy=594.0,
            ppx=422.0,
            ppy=242.0,
            model="brown_conrady",
            coeffs=[0.0] * 5,
        )
        stream = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intr))
        self.running = True
        self.t0 = time.monotonic_ns()
        return SimpleNamespace(get_stream=lambda kind: stream)

    def stop(self) -> None:
        with self.lock:
            if not self.running:
                raise RuntimeError("stop() cannot be called before start()")
            self.running = False
        self.fake.calls.append(("stop",))

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, Any]:
        if not self.running:
            raise RuntimeError("try_wait_for_frames cannot be called before start()")
        time.sleep(self.fake.period_s)
        with self.lock:
            if not self.running:
                raise RuntimeError("Frame didn't arrive within the timeout (pipeline stopped)")
            n = self.count
            self.count += 1
        return True, SimpleNamespace(get_depth_frame=lambda: self._frame(n))

    def _frame(self, n: int) -> FakeFrame:
        fake, sensor = self.fake, self.fake.devices[0].sensor
        hw_us = (time.monotonic_ns() - self.t0) // 1000 + 1_000_000  # the camera's own µs counter
        lead = fake.readout_lead_us
        metadata = {"frame_timestamp": hw_us, "sensor_timestamp": hw_us - lead} if fake.metadata else {}
        ready = sensor.options["global_time_enabled"].value == 1.0 and n >= fake.switch_after
        if ready:
            # librealsense maps the camera clock onto the host wall clock; the frame's readout started
            # latency_ms before it reaches the host.
            ms = (fake.wall_ns() - round(fake.latency_ms * 1e6)) / 1e6
            return FakeFrame(n, ms, "global_time", metadata, 848, 480)
        return FakeFrame(n, hw_us / 1000.0, "hardware_clock", metadata, 848, 480)


class FakeRealSense:
    """The pieces of pyrealsense2 the driver touches, recording what it asked for.

    Args:
        devices: The connected cameras.
        switch_after: Frames reported on ``hardware_clock`` before librealsense's global time is ready.
        metadata: Whether frames carry the ``frame_timestamp`` / ``sensor_timestamp`` metadata.
    """

    def __init__(self, devices: list[FakeDevice], switch_after: int = 3, metadata: bool = True) -> None:
        self.calls: list[tuple[Any, ...]] = []
        self.stream = SimpleNamespace(depth="depth")
        self.format = SimpleNamespace(z16="z16")
        self.option = SimpleNamespace(**{name: name for name in OPTION_NAMES})
        self.rs400_visual_preset = VisualPreset
        self.frame_metadata_value = SimpleNamespace(
            frame_timestamp="frame_timestamp", sensor_timestamp="sensor_timestamp"
        )
        self.camera_info = SimpleNamespace(serial_number="serial", usb_type_descriptor="usb")
        self.devices = devices
        self.switch_after = switch_after
        self.metadata = metadata
        self.period_s = 0.002
        self.latency_ms = 12.0
        self.readout_lead_us = 4000
        self.wall_ns = time.time_ns
        self.pipelines: list[FakePipeline] = []

    def context(self) -> Any:
        return SimpleNamespace(query_devices=lambda: self.devices)

    def rs400_advanced_mode(self, device: FakeDevice) -> Any:
        table = SimpleNamespace(disparityShift=0)
        return SimpleNamespace(
            is_enabled=lambda: device.advanced,
            load_json=lambda text: self.calls.append(("load_json", text)),
            get_depth_table=lambda: table,
            set_depth_table=lambda t: self.calls.append(("disparity_shift", t.disparityShift)),
        )

    def config(self) -> Any:
        return SimpleNamespace(
            enable_device=lambda s: self.calls.append(("enable_device", s)),
            enable_stream=lambda *a: self.calls.append(("enable_stream", *a)),
        )

    def pipeline(self, context: Any) -> FakePipeline:
        pipeline = FakePipeline(self)
        self.pipelines.append(pipeline)
        return pipeline


# ==================================================================================================
# abb-robot-client


class EGMRobotState(NamedTuple):
    """``abb_robot_client.egm.EGMRobotState`` (the fields the driver reads)."""

    joint_angles: np.ndarray
    rapid_running: bool
    motors_on: bool
    robot_message: Any


class _Message:
    """A protobuf-like message: ``HasField`` is true for the fields that were set."""

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)

    def HasField(self, name: str) -> bool:
        return name in self.__dict__


MCI_STOPPED, MCI_RUNNING = 2, 3


def egm_message(device_ns: int | None, mci: int = MCI_RUNNING) -> _Message:
    """An ``EgmRobot`` with ``feedBack.time`` (``None``: a controller that sends none) and ``mciState``."""
    feedback = _Message(joints=_Message(joints=[]))
    if device_ns is not None:
        feedback = _Message(
            joints=_Message(joints=[]),
            time=_Message(sec=device_ns // 1_000_000_000, usec=device_ns % 1_000_000_000 // 1000),
        )
    return _Message(
        feedBack=feedback, mciState=_Message(state=mci, MCI_STOPPED=MCI_STOPPED, MCI_RUNNING=MCI_RUNNING)
    )


class ABBException(Exception):  # noqa: N818 - the library's name
    """``abb_robot_client.rws.ABBException``."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class FakeController:
    """An IRC5 with EGM: RWS state, a RAPID flag, and an arm that tracks the last EGM target.

    Time is simulated: each packet advances the controller by one EGM period; ``host_ns`` (pass it as
    the driver's clock) returns the host time of the packet being read: its send time plus a delay of
    ``base_delay_ns`` and up to ``jitter_ns`` more (seeded), as Python's reads of a UDP socket see it.
    With ``real_time`` the controller sends on a 4 ms schedule of the host monotonic clock instead, and
    the delay is whatever the host's scheduling makes it.
    """

    start_deg: list[float]
    ctrl_state: str = "motoron"
    opmode: str = "AUTO"
    exec_state: str = "running"
    has_flag: bool = True
    feedback_time: bool = True
    period_ns: int = 4_000_000
    base_delay_ns: int = 300_000
    jitter_ns: int = 3_000_000
    drift: float = 20e-6
    hang: str | None = None
    real_sleep_s: float = 0.0005
    seed: int = 0
    real_time: bool = False
    flag: bool = False
    silent: bool = False
    packets: int = 0
    closed: bool = False
    stopped_cleanly: bool = False
    targets: list[np.ndarray] = field(default_factory=list)
    speeds: list[np.ndarray] = field(default_factory=list)
    host_times: list[int] = field(default_factory=list)
    send_times: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.deg = np.array(self.start_deg, dtype=float)
        self.rng = np.random.default_rng(self.seed)
        self.t_ns = 0
        self.host_now = 5_000_000_000
        self.stopping = False
        self.hung = threading.Event()
        self.t0_ns: int | None = None

    # -- the host clock the driver reads ----------------------------------------------------------

    def host_ns(self) -> int:
        return time.monotonic_ns() if self.real_time else self.host_now

    def true_host_ns(self, device_ns: int) -> int:
        """Host time at which the controller clock read ``device_ns`` (the truth stamps should match)."""
        return round((device_ns - 7_000_000_000) / (1 + self.drift)) + 5_000_000_000

    # -- EGM --------------------------------------------------------------------------------------

    def receive_from_robot(self, timeout: float = 0) -> tuple[bool, Any]:
        time.sleep(self.real_sleep_s)
        if self.silent or (not self.flag and not self.stopping):
            self.host_now += round(timeout * 1e9)  # select() waited its timeout
            return False, None
        self.t_ns += self.period_ns
        device_ns = 7_000_000_000 + round(self.t_ns * (1 + self.drift))
        if self.real_time:
            # The controller sends on its own schedule; the host reads each packet when it can.
            if self.t0_ns is None:
                self.t0_ns = time.monotonic_ns()
            due = self.t0_ns + self.t_ns
            time.sleep(max(due - time.monotonic_ns(), 0) / 1e9)
            self.host_now = time.monotonic_ns()
        else:
            delay = self.base_delay_ns + int(self.rng.integers(0, self.jitter_ns + 1))
            self.host_now = max(self.host_now + 1, 5_000_000_000 + self.t_ns + delay)
        self.packets += 1
        self.host_times.append(self.host_now)
        self.send_times.append(device_ns)
        mci = MCI_RUNNING
        if self.stopping:
            mci, self.stopping = MCI_STOPPED, False  # EGMStop ran: one last packet, then silence
            self.stopped_cleanly = True
        message = egm_message(device_ns if self.feedback_time else None, mci)
        return True, EGMRobotState(self.deg.copy(), True, self.ctrl_state == "motoron", message)

    def send_to_robot(self, joint_angles: np.ndarray, speed_ref: np.ndarray | None = None) -> bool:
        self.targets.append(np.asarray(joint_angles, dtype=float))
        self.speeds.append(np.asarray(speed_ref, dtype=float))
        self.deg = self.targets[-1].copy()
        return True

    def close(self) -> None:
        self.closed = True

    # -- RWS --------------------------------------------------------------------------------------

    def rws(self, url: str, user: str, password: str) -> Any:
        controller = self

        class RWS:
            def _maybe_hang(self, name: str) -> None:
                if controller.hang == name:
                    controller.hung.wait(30.0)

            def get_controller_state(self) -> str:
                self._maybe_hang("get_controller_state")
                return controller.ctrl_state

            def get_operation_mode(self) -> str:
                self._maybe_hang("get_operation_mode")
                return controller.opmode

            def get_execution_state(self) -> Any:
                return SimpleNamespace(ctrlexecstate=controller.exec_state, cycle="forever")

            def get_jointtarget(self, mechunit: str = "ROB_1") -> Any:
                return SimpleNamespace(robax=controller.deg.copy(), extax=np.zeros(6))

            def get_rapid_variable(self, var: str, task: str = "T_ROB1") -> str:
                if not controller.has_flag:
                    raise ABBException("Symbol not found", -1073445886)
                return "TRUE" if controller.flag else "FALSE"

            def set_rapid_variable(self, var: str, value: str, task: str = "T_ROB1") -> None:
                on = value == "TRUE"
                if controller.flag and not on:
                    controller.stopping = True  # the IPers trap runs EGMStop
                controller.flag = on

            def close(self) -> None:
                pass

        return RWS()

    def install(self, monkeypatch: Any) -> None:
        """Put this controller in place of ``abb_robot_client.rws`` and ``.egm``."""
        import sys

        monkeypatch.setitem(
            sys.modules, "abb_robot_client.rws", SimpleNamespace(RWS=self.rws, ABBException=ABBException)
        )
        monkeypatch.setitem(sys.modules, "abb_robot_client.egm", SimpleNamespace(EGM=lambda port: self))
