"""Intel RealSense D415 depth camera through ``pyrealsense2`` (extra ``cellscan[realsense]``).

The library is imported when :class:`RealSenseCamera` is constructed, never at module import. The pure
parts (config validation, intrinsics and distortion mapping, timestamp conversion, frame conversion) are
module functions that take plain objects, so they are tested without the library or a camera.

Clocks: the driver turns librealsense's *global time* on. In that domain librealsense maps the camera's
hardware clock onto the host system clock (ms since the Unix epoch, drift-corrected by periodic
device-time queries); :class:`FrameClock` then subtracts the host's wall-minus-monotonic offset sampled at
``start``, so :attr:`DepthFrame.stamp_ns` is on the host **monotonic** clock, the clock the robot
driver stamps joint states with. A camera without global time reports the *hardware clock* (a 32-bit
microsecond counter that wraps every ~71.6 min): those stamps are unwrapped and kept on the camera clock.
*System time* (host arrival time, used when frame metadata is unavailable) is refused: its USB latency
jitter would corrupt the robot-camera time alignment.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellscan.recordings.drivers.base import CameraDriver, DepthFrame
from cellscan.recordings.drivers.errors import DriverError, import_extra
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.models.camera import CameraIntrinsics

FRAME_ID = "camera_depth_optical_frame"
"""Optical frame of the depth stream (the name realsense-ros uses)."""

D415_DEPTH_MODES: dict[tuple[int, int], frozenset[int]] = {
    (1280, 720): frozenset({6, 15, 30}),
    (848, 480): frozenset({6, 15, 30, 60}),
    (640, 480): frozenset({6, 15, 30, 60}),
}
"""Supported (width, height) -> frame rates of the D415 depth stream (z16)."""

DEPTH_UNIT_RANGE_M = (1e-6, 0.01)
"""Range of the depth-units option, metres per count."""

DISPARITY_SHIFT_RANGE = (0, 511)
"""Range of the advanced-mode depth table's disparity shift."""

HARDWARE_CLOCK_WRAP_MS = 2**32 / 1000.0
"""Period of the D400 hardware clock (a 32-bit microsecond counter), ms."""

FRAME_TIMEOUT_MS = 5000
"""How long :meth:`RealSenseCamera.frames` waits for a frame before it reports the camera lost."""

_EXTRA = "realsense"


# --------------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class RealSenseConfig:
    """Settings of the D415 depth stream; validated on construction.

    Attributes:
        width: Depth image width, pixels.
        height: Depth image height, pixels.
        fps: Frame rate, frames per second.
        depth_unit_m: Metres per depth count (set on the device; it overrides the preset's value).
        preset_json: Optional advanced-mode preset exported from realsense-viewer.
        serial: Serial number of the camera to open; ``None`` opens the first one found.
        disparity_shift: Optional disparity shift (lowers MinZ and MaxZ); applied after the preset.
    """

    width: int = 848
    height: int = 480
    fps: int = 30
    depth_unit_m: float = 0.001
    preset_json: Path | None = None
    serial: str | None = None
    disparity_shift: int | None = None

    def __post_init__(self) -> None:
        validate_config(self)


def validate_config(config: RealSenseConfig) -> None:
    """Check a config against the D415's depth modes and option ranges.

    Raises:
        DriverError: A setting is out of range, or the preset is not a readable JSON object.
    """
    _check_mode(config.width, config.height, config.fps)
    lo, hi = DEPTH_UNIT_RANGE_M
    if not lo <= config.depth_unit_m <= hi:
        raise DriverError(f"realsense: depth_unit_m is {config.depth_unit_m}; expected {lo} to {hi} m")
    if config.serial is not None and not config.serial.strip():
        raise DriverError("realsense: serial is empty; give the camera's serial number or leave it unset")
    if config.disparity_shift is not None:
        lo_d, hi_d = DISPARITY_SHIFT_RANGE
        if not lo_d <= config.disparity_shift <= hi_d:
            raise DriverError(
                f"realsense: disparity_shift is {config.disparity_shift}; expected {lo_d} to {hi_d}"
            )
    if config.preset_json is not None:
        read_preset(config.preset_json)


def _check_mode(width: int, height: int, fps: int) -> None:
    rates = D415_DEPTH_MODES.get((width, height))
    if rates is None:
        modes = ", ".join(f"{w}x{h}" for w, h in D415_DEPTH_MODES)
        raise DriverError(
            f"realsense: depth mode {width}x{height} is not a D415 depth mode; expected {modes}"
        )
    if fps not in rates:
        raise DriverError(f"realsense: {width}x{height} runs at {sorted(rates)} fps; got {fps}")


def read_preset(path: Path) -> str:
    """Read an advanced-mode preset and check that it is a JSON object.

    Returns:
        The file's text, as ``rs400_advanced_mode.load_json`` takes it.

    Raises:
        DriverError: The file is missing, unreadable or not a JSON object.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DriverError(f"{path}: cannot read the RealSense preset ({type(exc).__name__})") from exc
    try:
        content = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DriverError(
            f"{path}: the RealSense preset is not valid JSON (line {exc.lineno}: {exc.msg})"
        ) from exc
    if not isinstance(content, dict):
        raise DriverError(
            f"{path}: the RealSense preset is a JSON {type(content).__name__}; expected an object"
        )
    return text


# --------------------------------------------------------------------------------------------------
# Intrinsics


def enum_name(value: Any) -> str:
    """Name of a pyrealsense2 enum value (``distortion.brown_conrady`` -> ``brown_conrady``).

    Plain strings pass through, so tests can use them in place of the library's enums.
    """
    name = getattr(value, "name", value)
    return str(name).rsplit(".", 1)[-1]


def ros_distortion(model: str, coeffs: tuple[float, ...]) -> tuple[str, tuple[float, ...]]:
    """Map a librealsense distortion model to the ``CameraInfo`` model realsense-ros publishes.

    Args:
        model: librealsense model name (``brown_conrady``, ``inverse_brown_conrady``, ``none``, ...).
        coeffs: The five librealsense coefficients.

    Returns:
        ``(distortion_model, distortion)`` in ROS terms, accepted by :meth:`CameraIntrinsics.colmap_model`.

    Raises:
        DriverError: The model has non-zero coefficients cellscan cannot represent.
    """
    zeros = (0.0,) * 5
    if model == "none" or not any(coeffs):
        # No distortion (D400 depth is rectified on the camera): ROS writes plumb_bob with zeros.
        return "plumb_bob", zeros
    if model == "brown_conrady":
        # librealsense orders them k1, k2, p1, p2, k3, as OpenCV's plumb_bob does.
        return "plumb_bob", tuple(coeffs[:5])
    if model == "kannala_brandt4":
        return "equidistant", tuple(coeffs[:4])
    # inverse_brown_conrady maps distorted to undistorted points: not plumb_bob, and not inverted here.
    raise DriverError(
        f"realsense: depth stream distortion {model} with coefficients {list(coeffs)} is not supported; "
        "expected brown_conrady, kannala_brandt4 or zero coefficients"
    )


def intrinsics_from_rs(intr: Any, frame_id: str = FRAME_ID) -> CameraIntrinsics:
    """Convert ``rs.intrinsics`` (or any object with its attributes) to :class:`CameraIntrinsics`.

    librealsense's ``ppx``/``ppy`` put pixel centres at integer coordinates, the ROS convention
    :class:`CameraIntrinsics` uses, so they are copied without a half-pixel shift.

    Args:
        intr: Object with ``width``, ``height``, ``fx``, ``fy``, ``ppx``, ``ppy``, ``model``, ``coeffs``.
        frame_id: Optical frame the depth is expressed in.

    Raises:
        DriverError: Non-positive size or focal length, or an unsupported distortion model.
    """
    model, distortion = ros_distortion(enum_name(intr.model), tuple(float(c) for c in intr.coeffs))
    result = CameraIntrinsics(
        width=int(intr.width),
        height=int(intr.height),
        fx=float(intr.fx),
        fy=float(intr.fy),
        cx=float(intr.ppx),
        cy=float(intr.ppy),
        distortion_model=model,
        distortion=distortion,
        frame_id=frame_id,
    )
    if min(result.width, result.height) <= 0 or min(result.fx, result.fy) <= 0:
        raise DriverError(
            f"realsense: depth intrinsics have size {result.width}x{result.height} and focal length "
            f"({result.fx}, {result.fy}); expected positive values"
        )
    try:
        result.colmap_model()  # fail at start, not in a later stage
    except RecordingContentError as exc:
        raise DriverError(f"realsense: {exc}") from exc
    return result


# --------------------------------------------------------------------------------------------------
# Timestamps and frames


def ms_to_ns(ms: float) -> int:
    """Milliseconds (float) to integer nanoseconds without float rounding of the large part.

    ``round(ms * 1e6)`` would round epoch-sized stamps (~1.7e18 ns) to 256 ns steps; splitting off the
    whole milliseconds keeps the input's own resolution.
    """
    whole = math.floor(ms)
    return int(whole) * 1_000_000 + round((ms - whole) * 1e6)


def wall_minus_monotonic_ns() -> int:
    """Host wall clock minus host monotonic clock, ns (sampled now)."""
    return time.time_ns() - time.monotonic_ns()


class FrameClock:
    """Converts librealsense frame timestamps (ms, per timestamp domain) to driver stamps (ns).

    One clock serves one stream: the first frame's domain is pinned and a change is an error, because
    stamps of two domains cannot be mixed in one recording.

    Args:
        wall_minus_monotonic_ns: Host wall-minus-monotonic offset, subtracted from global-time stamps.
    """

    def __init__(self, wall_minus_monotonic_ns: int) -> None:
        self._offset_ns = wall_minus_monotonic_ns
        self._domain: str | None = None
        self._last_ms: float | None = None
        self._wraps = 0

    @property
    def domain(self) -> str | None:
        """The timestamp domain of the stream (``None`` before the first frame)."""
        return self._domain

    def to_ns(self, timestamp_ms: float, domain: Any) -> int:
        """Stamp of a frame, ns.

        Args:
            timestamp_ms: ``frame.get_timestamp()``.
            domain: ``frame.get_frame_timestamp_domain()`` (or its name).

        Returns:
            Host monotonic ns (global time) or unwrapped camera-clock ns (hardware clock).

        Raises:
            DriverError: System-time stamps, an unknown domain, or a domain change mid-stream.
        """
        name = enum_name(domain)
        if self._domain is None:
            self._domain = name
        elif name != self._domain:
            raise DriverError(f"realsense: frame timestamp domain changed from {self._domain} to {name}")
        if name == "global_time":
            return ms_to_ns(timestamp_ms) - self._offset_ns
        if name == "hardware_clock":
            return ms_to_ns(self._unwrap(timestamp_ms))
        if name == "system_time":
            raise DriverError(
                "realsense: frames carry system_time stamps (host arrival time) because frame metadata is "
                "unavailable; install the librealsense udev rules/metadata support (the PyPI wheel's "
                "libusb backend has it)"
            )
        raise DriverError(f"realsense: unknown frame timestamp domain {name!r}")

    def _unwrap(self, ms: float) -> float:
        # A jump back by more than half the period is the 32-bit counter wrapping, not reordering.
        if self._last_ms is not None and ms < self._last_ms - HARDWARE_CLOCK_WRAP_MS / 2:
            self._wraps += 1
        self._last_ms = ms
        return ms + self._wraps * HARDWARE_CLOCK_WRAP_MS


def depth_from_buffer(buf: Any, width: int, height: int, stride_bytes: int | None = None) -> np.ndarray:
    """Copy a z16 frame buffer into a ``(height, width)`` uint16 array.

    The copy matters: librealsense recycles the frame's memory once the frame is released.

    Args:
        buf: Anything with the buffer protocol (``frame.get_data()``, ``bytes``).
        width: Image width, pixels.
        height: Image height, pixels.
        stride_bytes: Bytes per row; ``None`` means ``2 * width`` (no padding).

    Raises:
        DriverError: The buffer size does not match the image size.
    """
    stride = 2 * width if stride_bytes is None else stride_bytes
    raw = np.frombuffer(memoryview(buf).cast("B"), dtype=np.uint8)
    if stride < 2 * width or raw.size != stride * height:
        raise DriverError(
            f"realsense: depth buffer has {raw.size} bytes; expected {height} rows of {stride} bytes "
            f"for {width}x{height} z16"
        )
    # The row slice drops stride padding; astype makes the native-order copy.
    return raw.reshape(height, stride)[:, : 2 * width].view("<u2").astype(np.uint16)


def depth_frame_from(frame: Any, clock: FrameClock) -> DepthFrame:
    """Convert an ``rs.depth_frame`` (or an object with its getters) to a :class:`DepthFrame`.

    Raises:
        DriverError: A bad buffer or timestamp domain.
    """
    width, height = int(frame.get_width()), int(frame.get_height())
    depth = depth_from_buffer(frame.get_data(), width, height, int(frame.get_stride_in_bytes()))
    stamp_ns = clock.to_ns(float(frame.get_timestamp()), frame.get_frame_timestamp_domain())
    return DepthFrame(stamp_ns=stamp_ns, depth=depth, sequence=int(frame.get_frame_number()))


# --------------------------------------------------------------------------------------------------
# The driver


class RealSenseCamera(CameraDriver):
    """A D415 streaming depth through librealsense.

    Args:
        config: Stream settings (defaults: 848x480 at 30 fps, 1 mm depth units).

    Raises:
        DriverError: pyrealsense2 is not installed (``pip install 'cellscan[realsense]'``).
    """

    def __init__(self, config: RealSenseConfig | None = None) -> None:
        self._config = RealSenseConfig() if config is None else config
        self._rs: Any = import_extra("pyrealsense2", _EXTRA)
        self._pipeline: Any = None
        self._intrinsics: CameraIntrinsics | None = None
        self._depth_unit_m = self._config.depth_unit_m
        self._clock = FrameClock(0)
        self._serial = ""

    @property
    def config(self) -> RealSenseConfig:
        """The stream settings."""
        return self._config

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Depth intrinsics read from the camera at ``start``."""
        if self._intrinsics is None:
            raise DriverError("realsense: intrinsics are read at start(); start the camera first")
        return self._intrinsics

    @property
    def depth_unit_m(self) -> float:
        """Metres per depth count (read back from the device after ``start``)."""
        return self._depth_unit_m

    @property
    def timestamp_domain(self) -> str | None:
        """Timestamp domain of the frames so far (``global_time`` or ``hardware_clock``)."""
        return self._clock.domain

    def start(self) -> None:
        """Open the camera, apply the preset and options, and start the depth stream.

        Raises:
            DriverError: No (matching) camera, USB 2 link, advanced mode off, or librealsense failed.
        """
        if self._pipeline is not None:
            return
        context = self._call("create a context", self._rs.context)
        device = self._find_device(context)
        self._configure(device)
        pipeline, profile = self._start_pipeline(context)
        try:
            self._intrinsics = intrinsics_from_rs(
                self._call("read the intrinsics", self._read_intrinsics, profile)
            )
        except DriverError:
            pipeline.stop()
            raise
        self._clock = FrameClock(wall_minus_monotonic_ns())
        self._pipeline = pipeline

    def stop(self) -> None:
        """Stop the depth stream (safe to call twice)."""
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            # RuntimeError: already stopped (device unplugged), nothing left to release.
            with contextlib.suppress(RuntimeError):
                pipeline.stop()

    def frames(self) -> Iterator[DepthFrame]:
        """Yield depth frames until :meth:`stop`.

        Raises:
            DriverError: Not started, no frame within ``FRAME_TIMEOUT_MS``, or a bad frame.
        """
        if self._pipeline is None:
            raise DriverError("realsense: frames() needs a started camera; call start() first")
        while (pipeline := self._pipeline) is not None:
            try:
                ok, frameset = pipeline.try_wait_for_frames(FRAME_TIMEOUT_MS)
            except RuntimeError:
                ok, frameset = False, None  # stop() from another thread interrupts the wait
            if self._pipeline is None:
                return
            if not ok:
                raise DriverError(
                    f"{self._label}: no depth frame within {FRAME_TIMEOUT_MS} ms; check the USB 3 connection"
                )
            depth = frameset.get_depth_frame()
            if depth:  # an empty frame (no depth in this set) is falsy
                yield depth_frame_from(depth, self._clock)

    # ----------------------------------------------------------------------------------------------
    # start() steps

    @property
    def _label(self) -> str:
        return f"RealSense {self._serial}" if self._serial else "realsense"

    def _call(self, what: str, fn: Any, *args: Any) -> Any:
        # librealsense raises RuntimeError (or its rs.error subclasses) with multi-line messages.
        try:
            return fn(*args)
        except RuntimeError as exc:
            detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DriverError(f"{self._label}: cannot {what} ({detail})") from exc

    def _find_device(self, context: Any) -> Any:
        rs = self._rs
        devices = list(self._call("list devices", context.query_devices))
        if not devices:
            raise DriverError("realsense: no RealSense device found; connect the D415 to a USB 3 port")
        serials = [
            str(self._call("read a serial number", d.get_info, rs.camera_info.serial_number)) for d in devices
        ]
        wanted = self._config.serial
        if wanted is not None and wanted not in serials:
            raise DriverError(f"realsense: no RealSense device with serial {wanted}; found {serials}")
        index = serials.index(wanted) if wanted is not None else 0
        self._serial = serials[index]
        device = devices[index]
        self._check_usb(device)
        return device

    def _check_usb(self, device: Any) -> None:
        info = self._rs.camera_info.usb_type_descriptor
        usb = str(device.get_info(info)) if device.supports(info) else ""
        # USB 2 cannot carry the depth modes above; librealsense would fail later with a vaguer error.
        if usb.startswith("2"):
            raise DriverError(f"{self._label}: connected over USB {usb}; connect it to a USB 3 port")

    def _configure(self, device: Any) -> None:
        rs, config = self._rs, self._config
        if config.preset_json is not None or config.disparity_shift is not None:
            advanced = self._advanced_mode(device)
            if config.preset_json is not None:
                self._call("load the preset", advanced.load_json, read_preset(config.preset_json))
            if config.disparity_shift is not None:
                table = self._call("read the depth table", advanced.get_depth_table)
                table.disparityShift = config.disparity_shift
                self._call("set the disparity shift", advanced.set_depth_table, table)
        sensor = self._call("open the depth sensor", device.first_depth_sensor)
        # After the preset, because a preset carries its own depth units.
        self._call("set depth units", sensor.set_option, rs.option.depth_units, config.depth_unit_m)
        self._depth_unit_m = float(self._call("read depth units", sensor.get_depth_scale))
        if abs(self._depth_unit_m - config.depth_unit_m) > 1e-3 * config.depth_unit_m:
            raise DriverError(
                f"{self._label}: depth units read back as {self._depth_unit_m} m; "
                f"requested {config.depth_unit_m} m"
            )
        if sensor.supports(rs.option.global_time_enabled):
            # Global time keeps stamps drift-corrected against the host clock (see the module docstring).
            self._call("enable global time", sensor.set_option, rs.option.global_time_enabled, 1.0)

    def _advanced_mode(self, device: Any) -> Any:
        advanced = self._call("open advanced mode", self._rs.rs400_advanced_mode, device)
        if not advanced.is_enabled():
            # Enabling it restarts the camera, so it is left to the user rather than done silently.
            raise DriverError(
                f"{self._label}: advanced mode is off, needed for the preset and disparity shift; enable it "
                "once in realsense-viewer (it persists on the camera)"
            )
        return advanced

    def _start_pipeline(self, context: Any) -> tuple[Any, Any]:
        rs, config = self._rs, self._config
        rs_config = rs.config()
        rs_config.enable_device(self._serial)
        rs_config.enable_stream(rs.stream.depth, config.width, config.height, rs.format.z16, config.fps)
        pipeline = rs.pipeline(context)
        profile = self._call(
            f"start depth {config.width}x{config.height} at {config.fps} fps", pipeline.start, rs_config
        )
        return pipeline, profile

    def _read_intrinsics(self, profile: Any) -> Any:
        return profile.get_stream(self._rs.stream.depth).as_video_stream_profile().get_intrinsics()
