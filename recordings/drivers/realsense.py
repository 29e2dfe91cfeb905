"""Intel RealSense D415 depth camera through ``pyrealsense2`` (extra ``cellscan[realsense]``).

The library is imported when :class:`RealSenseCamera` is constructed, never at module import. The pure
parts (config validation, option checks, intrinsics and distortion mapping, timestamp conversion, frame
conversion) are module functions that take plain objects, so they are tested without the library or a
camera.

Set-up at ``start``: the built-in visual preset (High Accuracy by default), then an optional
advanced-mode preset JSON and disparity shift, then depth units (only where the camera lets them be
set: a stock D415 reports them read-only), manual exposure, laser power and the emitter, each checked
against the option's read-only flag and range before it is written, as librealsense would refuse it.

Clocks: the driver turns librealsense's *global time* on. In that domain librealsense maps the camera's
hardware clock onto the host **wall** clock (ms since the Unix epoch, a regression over periodic
device-time queries). It reports the *hardware clock* until that helper has its first sample, so
``start`` waits (bounded by ``GLOBAL_TIME_WAIT_S``) for the first global-time frame and refuses a camera
that never gets there. :class:`FrameClock` then subtracts the host's wall-minus-monotonic offset,
resampled at every frame (so an NTP step of the wall clock does not move camera stamps against the
robot's), which puts :attr:`DepthFrame.stamp_ns` on the host **monotonic** clock, the clock the robot
driver maps its stamps onto. ``get_timestamp()`` marks the start of readout; where the frame carries the
``frame_timestamp`` and ``sensor_timestamp`` metadata (mid-exposure, both on the camera clock) the
stamp is moved to mid-exposure, and otherwise the exposure must be fixed, so that the lead of
mid-exposure over readout stays constant (ingest's ``time_offset_s`` absorbs it). *System time* (host
arrival time, used when frame metadata is unavailable) is refused.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellscan.recordings.drivers.base import CameraDriver, DepthFrame
from cellscan.recordings.drivers.clocks import HOST_MONOTONIC, ClockInfo, check_lag, lag_stats
from cellscan.recordings.drivers.errors import DriverError, import_extra
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.models.camera import CameraIntrinsics

FRAME_ID = "camera_depth_optical_frame"
"""Optical frame of the depth stream (the name realsense-ros uses)."""

D415_DEPTH_MODES: dict[tuple[int, int], frozenset[int]] = {
    (1280, 720): frozenset({6, 15, 30}),
    (848, 480): frozenset({6, 15, 30, 60, 90}),
    (640, 480): frozenset({6, 15, 30, 60, 90}),
}
"""Supported (width, height) -> frame rates of the D415 depth stream (z16)."""

DEPTH_UNIT_RANGE_M = (1e-6, 0.01)
"""Range of the depth-units option, metres per count."""

DISPARITY_SHIFT_RANGE = (0, 511)
"""Range of the advanced-mode depth table's disparity shift."""

VISUAL_PRESETS = ("custom", "default", "hand", "high_accuracy", "high_density", "medium_density")
"""Names of ``rs.rs400_visual_preset`` values, the D400 built-in presets."""

FRAME_TIMEOUT_MS = 5000
"""How long :meth:`RealSenseCamera.frames` waits for a frame before it reports the camera lost."""

GLOBAL_TIME_WAIT_S = 3.0
"""How long ``start`` waits for librealsense's global time (its helper samples every 100 ms)."""

CLOCK_CHECK_FRAMES = 15
"""Global-time frames whose arrival lag ``start`` measures, to check the camera clock against the host."""

WALL_STEP_NS = 1_000_000
"""A change of the host's wall-minus-monotonic offset this large between frames is a wall-clock step."""

MID_EXPOSURE = "mid_exposure"
"""Stamp point: mid-exposure, from the ``sensor_timestamp`` metadata."""

READOUT_START = "readout_start"
"""Stamp point: start of readout (``get_timestamp()``), at a fixed exposure."""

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
        visual_preset: Built-in preset applied first (``VISUAL_PRESETS``); ``None`` leaves the camera's.
        exposure_us: Manual exposure, microseconds (short, against motion blur on a moving camera);
            ``None`` turns auto-exposure on.
        laser_power_mw: Projector power, milliwatts (the D415's most by default: a short exposure
            needs the light); ``None`` leaves the preset's.
        emitter_enabled: Projector on (the D415's texture for stereo matching on plain surfaces).
    """

    width: int = 848
    height: int = 480
    fps: int = 30
    depth_unit_m: float = 0.001
    preset_json: Path | None = None
    serial: str | None = None
    disparity_shift: int | None = None
    visual_preset: str | None = "high_accuracy"
    exposure_us: float | None = 8000.0
    laser_power_mw: float | None = 360.0
    emitter_enabled: bool = True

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
    if config.visual_preset is not None and config.visual_preset not in VISUAL_PRESETS:
        raise DriverError(
            f"realsense: visual_preset is {config.visual_preset!r}; expected one of "
            f"{', '.join(VISUAL_PRESETS)}"
        )
    if config.exposure_us is not None and not config.exposure_us > 0:
        raise DriverError(f"realsense: exposure_us is {config.exposure_us}; expected a positive exposure")
    if config.laser_power_mw is not None and not config.laser_power_mw >= 0:
        raise DriverError(f"realsense: laser_power_mw is {config.laser_power_mw}; expected 0 or more")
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
# Options


def set_option_checked(sensor: Any, option: Any, name: str, value: float, label: str) -> float:
    """Write a sensor option the way librealsense allows it, and read it back.

    librealsense throws on an unsupported or read-only option and on a value outside the option's
    range; checking first gives an error that names the option and the way out.

    Args:
        sensor: An ``rs.sensor`` (anything with the ``rs.options`` methods).
        option: The ``rs.option`` value.
        name: The option's name, for messages.
        value: The value to write.
        label: The camera, for messages.

    Returns:
        The value read back.

    Raises:
        DriverError: The option is unsupported, read-only or the value out of range.
    """
    if not sensor.supports(option):
        raise DriverError(f"{label}: option {name} is not supported by this camera")
    if sensor.is_option_read_only(option):
        raise DriverError(f"{label}: option {name} is read-only on this camera; cannot set it to {value:g}")
    limits = sensor.get_option_range(option)
    if not float(limits.min) <= value <= float(limits.max):
        raise DriverError(
            f"{label}: {name} {value:g} is outside the camera's range {float(limits.min):g} to "
            f"{float(limits.max):g}"
        )
    sensor.set_option(option, float(value))
    return float(sensor.get_option(option))


def apply_depth_units(sensor: Any, option: Any, requested_m: float, label: str) -> float:
    """Set depth units where the camera allows it; otherwise accept them only if they already match.

    librealsense makes ``depth_units`` writable on a D400 only in advanced mode with firmware 5.6.3.0
    or later; a stock D415 reports it read-only (at 1 mm), and writing it throws.

    Returns:
        Metres per count, read back from the sensor (``get_depth_scale``).

    Raises:
        DriverError: Read-only units that differ from the request, or the read-back differs.
    """
    writable = bool(sensor.supports(option)) and not sensor.is_option_read_only(option)
    if writable:
        sensor.set_option(option, float(requested_m))
    scale = float(sensor.get_depth_scale())
    if abs(scale - requested_m) > 1e-3 * requested_m:
        if not writable:
            raise DriverError(
                f"{label}: depth_units is read-only on this camera (advanced mode off, or firmware before "
                f"5.6.3.0) and reads {scale:g} m; requested {requested_m:g} m: enable advanced mode or "
                f"request {scale:g}"
            )
        raise DriverError(f"{label}: depth units read back as {scale} m; requested {requested_m} m")
    return scale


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
    """Host wall clock minus host monotonic clock, ns (sampled now, between two monotonic reads)."""
    before = time.monotonic_ns()
    wall = time.time_ns()
    after = time.monotonic_ns()
    return wall - (before + after) // 2


class FrameClock:
    """Converts librealsense frame timestamps (ms, per timestamp domain) to host-monotonic ns.

    Frames on the hardware clock before the first global-time frame are warm-up (librealsense has not
    yet mapped its clock) and get no stamp; after it, any other domain is an error, because stamps of
    two domains cannot be mixed in one recording. The stamp point (mid-exposure or readout start) is
    chosen at the first global-time frame and kept.

    Args:
        wall_minus_monotonic: Returns the host's current wall-minus-monotonic offset, ns; sampled per frame.
        fixed_exposure_us: The manual exposure, or ``None`` under auto-exposure (then frames must carry
            the mid-exposure metadata).
    """

    def __init__(
        self,
        wall_minus_monotonic: Callable[[], int] = wall_minus_monotonic_ns,
        fixed_exposure_us: float | None = None,
    ) -> None:
        self._offset = wall_minus_monotonic
        self._fixed_exposure_us = fixed_exposure_us
        self._global = False
        self._last_offset: int | None = None
        self.warmup_frames = 0
        """Hardware-clock frames seen before global time."""
        self.stamp_point: str | None = None
        """``MID_EXPOSURE`` or ``READOUT_START`` (``None`` before the first global-time frame)."""
        self.wall_steps_ns: list[int] = []
        """Steps of the host's wall-minus-monotonic offset seen between frames."""

    @property
    def domain(self) -> str | None:
        """``global_time`` once reached, ``hardware_clock`` while warming up, ``None`` before any frame."""
        if self._global:
            return "global_time"
        return "hardware_clock" if self.warmup_frames else None

    def to_ns(self, timestamp_ms: float, domain: Any, readout_lead_us: float | None = None) -> int | None:
        """Stamp of a frame on the host monotonic clock, ns; ``None`` for a warm-up frame.

        Args:
            timestamp_ms: ``frame.get_timestamp()`` (start of readout).
            domain: ``frame.get_frame_timestamp_domain()`` (or its name).
            readout_lead_us: ``frame_timestamp`` minus ``sensor_timestamp`` metadata (how long readout
                starts after mid-exposure), or ``None`` where the frame lacks them.

        Raises:
            DriverError: System-time stamps, an unknown domain, a fall-back from global time, or a frame
                without the metadata its stamp point needs.
        """
        name = enum_name(domain)
        if name == "hardware_clock":
            if self._global:
                raise DriverError(
                    "realsense: frame timestamp domain changed from global_time to hardware_clock"
                )
            self.warmup_frames += 1
            return None
        if name == "system_time":
            raise DriverError(
                "realsense: frames carry system_time stamps (host arrival time) because frame metadata is "
                "unavailable; install the librealsense udev rules/metadata support (the PyPI wheel's "
                "libusb backend has it)"
            )
        if name != "global_time":
            raise DriverError(f"realsense: unknown frame timestamp domain {name!r}")
        if not self._global:
            self._global = True
            self.stamp_point = self._choose_stamp_point(readout_lead_us)
        ms = timestamp_ms
        if self.stamp_point == MID_EXPOSURE:
            if readout_lead_us is None:
                raise DriverError(
                    "realsense: a frame lacks the sensor_timestamp metadata the earlier frames had; "
                    "check the metadata support"
                )
            ms = timestamp_ms - readout_lead_us / 1000.0
        return ms_to_ns(ms) - self._sample_offset()

    def _choose_stamp_point(self, readout_lead_us: float | None) -> str:
        if readout_lead_us is not None:
            return MID_EXPOSURE
        if self._fixed_exposure_us is not None:
            return READOUT_START
        raise DriverError(
            "realsense: frames carry no sensor_timestamp metadata and auto-exposure is on, so the stamp "
            "(start of readout) would wander by up to half a frame against mid-exposure; install the "
            "metadata support or set a manual exposure (exposure_us)"
        )

    def _sample_offset(self) -> int:
        offset = self._offset()
        if self._last_offset is not None and abs(offset - self._last_offset) > WALL_STEP_NS:
            self.wall_steps_ns.append(offset - self._last_offset)
        self._last_offset = offset
        return offset

    def describe(self) -> str:
        """How the stamps are made, in words."""
        point = {
            MID_EXPOSURE: "mid-exposure (sensor_timestamp metadata)",
            READOUT_START: f"start of readout at a fixed exposure of {self._fixed_exposure_us:g} us",
        }.get(self.stamp_point or "", "not yet known")
        return (
            "librealsense global_time (camera clock mapped to the host wall clock) minus the host's "
            f"wall-minus-monotonic offset sampled per frame; stamp point: {point}"
        )


def readout_lead_us(frame: Any, metadata: Any) -> float | None:
    """``frame_timestamp`` minus ``sensor_timestamp`` metadata of a frame, us (``None`` without them).

    Args:
        frame: An ``rs.frame``.
        metadata: ``rs.frame_metadata_value`` (the enum with ``frame_timestamp`` and ``sensor_timestamp``).
    """
    start, mid = metadata.frame_timestamp, metadata.sensor_timestamp
    if not (frame.supports_frame_metadata(start) and frame.supports_frame_metadata(mid)):
        return None
    return float(frame.get_frame_metadata(start)) - float(frame.get_frame_metadata(mid))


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


def depth_frame_from(frame: Any, clock: FrameClock, metadata: Any = None) -> DepthFrame | None:
    """Convert an ``rs.depth_frame`` (or an object with its getters) to a :class:`DepthFrame`.

    Args:
        frame: The depth frame.
        clock: The stream's clock.
        metadata: ``rs.frame_metadata_value``, to read the mid-exposure metadata; ``None`` skips it.

    Returns:
        The frame, or ``None`` for a warm-up frame still on the hardware clock.

    Raises:
        DriverError: A bad buffer or timestamp domain.
    """
    lead = None if metadata is None else readout_lead_us(frame, metadata)
    stamp_ns = clock.to_ns(float(frame.get_timestamp()), frame.get_frame_timestamp_domain(), lead)
    if stamp_ns is None:
        return None
    width, height = int(frame.get_width()), int(frame.get_height())
    depth = depth_from_buffer(frame.get_data(), width, height, int(frame.get_stride_in_bytes()))
    return DepthFrame(stamp_ns=stamp_ns, depth=depth, sequence=int(frame.get_frame_number()))


# --------------------------------------------------------------------------------------------------
# The driver


class RealSenseCamera(CameraDriver):
    """A D415 streaming depth through librealsense.

    Args:
        config: Stream settings (defaults: 848x480 at 30 fps, 1 mm depth units, High Accuracy preset,
            8 ms manual exposure).
        wall_minus_monotonic: The host offset source (replaceable for tests).

    Raises:
        DriverError: pyrealsense2 is not installed (``pip install 'cellscan[realsense]'``).
    """

    def __init__(
        self,
        config: RealSenseConfig | None = None,
        wall_minus_monotonic: Callable[[], int] = wall_minus_monotonic_ns,
    ) -> None:
        self._config = RealSenseConfig() if config is None else config
        self._rs: Any = import_extra("pyrealsense2", _EXTRA)
        self._wall_minus_monotonic = wall_minus_monotonic
        self._pipeline: Any = None
        self._intrinsics: CameraIntrinsics | None = None
        self._depth_unit_m = self._config.depth_unit_m
        self._clock = FrameClock(wall_minus_monotonic, self._config.exposure_us)
        self._lag: tuple[int, int, int] | None = None
        self._serial = ""
        self._settings: dict[str, float] = {}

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
        """Timestamp domain of the frames so far (``global_time`` after ``start``)."""
        return self._clock.domain

    @property
    def settings(self) -> dict[str, float]:
        """Option values read back from the camera at ``start`` (name -> value)."""
        return dict(self._settings)

    @property
    def serial(self) -> str:
        """Serial number of the opened camera (empty before ``start``)."""
        return self._serial

    @property
    def clock_info(self) -> ClockInfo:
        """Host-monotonic stamps, with the arrival lag measured at ``start`` and any wall-clock steps."""
        notes: tuple[str, ...] = ()
        steps = self._clock.wall_steps_ns
        if steps:
            worst = max(steps, key=abs) / 1e6
            notes = (
                f"the host wall clock stepped {len(steps)} time(s), at most {worst:+.1f} ms; librealsense's "
                "global time follows a step over its regression window (about 15 s), so frames in that "
                "window are stamped less accurately",
            )
        samples, latency, spread = self._lag if self._lag is not None else (0, None, None)
        return ClockInfo(
            timebase=HOST_MONOTONIC,
            source=self._clock.describe(),
            samples=samples,
            latency_ns=latency,
            spread_ns=spread,
            notes=notes,
        )

    def start(self) -> None:
        """Open the camera, apply the presets and options, start the stream and wait for global time.

        Raises:
            DriverError: No (matching) camera, USB 2 link, an option the camera refuses, no global time
                within ``GLOBAL_TIME_WAIT_S``, camera and host clocks that disagree, or librealsense failed.
        """
        if self._pipeline is not None:
            return
        context = self._call("create a context", self._rs.context)
        device = self._find_device(context)
        self._configure(device)
        pipeline, profile = self._start_pipeline(context)
        self._clock = FrameClock(self._wall_minus_monotonic, self._config.exposure_us)
        self._pipeline = pipeline
        try:
            self._intrinsics = intrinsics_from_rs(
                self._call("read the intrinsics", self._read_intrinsics, profile)
            )
            self._settle_clock()
        except DriverError:
            self.stop()
            raise

    def stop(self) -> None:
        """Stop the depth stream (safe to call twice, and while another thread reads frames)."""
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
        while (item := self._next_frame()) is not None:
            frame, _ = item
            if frame is not None:
                yield frame

    # ----------------------------------------------------------------------------------------------
    # Frames

    def _next_frame(self) -> tuple[DepthFrame | None, int] | None:
        """The next depth frame and its host arrival (ns); ``None`` once stopped."""
        while (pipeline := self._pipeline) is not None:
            try:
                ok, frameset = pipeline.try_wait_for_frames(FRAME_TIMEOUT_MS)
            except RuntimeError:
                ok, frameset = False, None  # stop() from another thread interrupts the wait
            arrival = time.monotonic_ns()
            if self._pipeline is None:
                return None
            if not ok:
                raise DriverError(
                    f"{self._label}: no depth frame within {FRAME_TIMEOUT_MS} ms; check the USB 3 connection"
                )
            depth = frameset.get_depth_frame()
            if depth:  # an empty frame (no depth in this set) is falsy
                return depth_frame_from(depth, self._clock, self._rs.frame_metadata_value), arrival
        return None

    def _settle_clock(self) -> None:
        """Wait for global time, then measure how far frames arrive behind their stamps."""
        deadline = time.monotonic() + GLOBAL_TIME_WAIT_S
        arrivals: list[int] = []
        stamps: list[int] = []
        while len(stamps) < CLOCK_CHECK_FRAMES:
            item = self._next_frame()
            if item is None:
                raise DriverError(f"{self._label}: stopped while checking the clock")
            frame, arrival = item
            if frame is not None:
                arrivals.append(arrival)
                stamps.append(frame.stamp_ns)
            elif time.monotonic() > deadline:
                raise DriverError(
                    f"{self._label}: frames stayed on hardware_clock for {GLOBAL_TIME_WAIT_S} s "
                    f"({self._clock.warmup_frames} frames): librealsense's global time never became ready, "
                    "so camera stamps cannot be related to the robot's; update the firmware and librealsense"
                )
        latency, spread = lag_stats(arrivals, stamps)
        self._lag = (len(stamps), latency, spread)
        check_lag("camera", self.clock_info)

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
        sensor = self._call("open the depth sensor", device.first_depth_sensor)
        self._settings = {}
        # The built-in preset first: it resets exposure, laser power and depth units.
        if config.visual_preset is not None:
            preset = float(int(getattr(rs.rs400_visual_preset, config.visual_preset)))
            self._set(sensor, "visual_preset", preset)
        if config.preset_json is not None or config.disparity_shift is not None:
            advanced = self._advanced_mode(device)
            if config.preset_json is not None:
                self._call("load the preset", advanced.load_json, read_preset(config.preset_json))
            if config.disparity_shift is not None:
                table = self._call("read the depth table", advanced.get_depth_table)
                table.disparityShift = config.disparity_shift
                self._call("set the disparity shift", advanced.set_depth_table, table)
        # After the presets, because a preset carries its own depth units.
        self._depth_unit_m = self._call(
            "set depth units",
            apply_depth_units,
            sensor,
            rs.option.depth_units,
            config.depth_unit_m,
            self._label,
        )
        self._settings["depth_units"] = self._depth_unit_m
        if config.exposure_us is not None:
            self._set(sensor, "enable_auto_exposure", 0.0)
            self._set(sensor, "exposure", config.exposure_us)
        else:
            self._set(sensor, "enable_auto_exposure", 1.0)
        if config.laser_power_mw is not None:
            self._set(sensor, "laser_power", config.laser_power_mw)
        self._set(sensor, "emitter_enabled", 1.0 if config.emitter_enabled else 0.0)
        # Global time puts frame stamps on the host clock (see the module docstring); without it the
        # camera's stamps cannot be related to the robot's.
        self._set(sensor, "global_time_enabled", 1.0)

    def _set(self, sensor: Any, name: str, value: float) -> None:
        option = getattr(self._rs.option, name)
        self._settings[name] = self._call(
            f"set {name}", set_option_checked, sensor, option, name, value, self._label
        )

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
