"""ABB IRB 2600 on an IRC5 controller through ``abb-robot-client`` (extra ``cellscan[abb]``).

Two channels: RWS (Robot Web Services, HTTP on the controller's **WAN** port, as abb-robot-client's
documentation requires) checks at ``start`` that the controller is reachable, the motors are on, the
operation mode is AUTO and RAPID is running, and raises and lowers the RAPID flag that starts and ends
the EGM motion; EGM (Externally Guided Motion, UDP) carries the motion. The controller sends an EGM
packet every cycle (up to 250 Hz) with the measured axis angles; the driver answers each packet with the
joint target due at that moment, so the control loop is paced by the robot. The RAPID side is the module
:func:`~cellscan.recordings.drivers.abb_rapid.rapid_module` writes: it moves to the trajectory's start
with ``MoveAbsJ``, waits for the flag, runs ``EGMActJoint``/``EGMRunJoint``, and ends EGM with
``EGMStop`` when the flag is lowered (a clean stop, not the communication timeout that closing the socket
would cause). Every RWS request runs under ``rws_timeout_s``: the library's requests carry no timeout,
and a hanging controller must not block ``start``.

Units: ABB reports and takes axis angles in **degrees**, in the controller's axis convention. The
ROS-Industrial IRB 2600 URDF that ``RobotModel`` loads uses the same zero
and positive direction per axis (ROS-Industrial's ``abb_driver`` converts with a plain deg-rad scale for
this serial-link arm), so the conversion here is ``rad = deg * pi / 180`` and nothing else. Trajectories
are checked against the URDF limits and against the EGM speed cap (RAPID ``\\MaxSpeedDeviation``), which
the controller would otherwise enforce by lagging the trajectory silently.

Clock: each EGM packet carries the controller's own microsecond clock (``feedBack.time``). The driver
maps it onto the host monotonic clock with :class:`~cellscan.recordings.drivers.clocks.DeviceClockMapper`
(the least arrival-minus-controller difference over a sliding window), so joint states keep the
controller's timing instead of the millisecond jitter of the moment Python reads the packet. ``start``
measures the offset and the arrival jitter over ``clock_sync_packets`` packets and checks the packet
period against ``rate_hz``. A controller without ``feedBack.time`` falls back to receive times, and says so
in :attr:`AbbRobot.clock_info`.

The library is imported when :class:`AbbRobot` is constructed, never at module import.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import numpy.typing as npt

from cellscan.recordings.drivers.base import JointSample, RobotDriver
from cellscan.recordings.drivers.clocks import (
    HOST_MONOTONIC,
    ClockInfo,
    DeviceClockMapper,
    check_lag,
    median_ns,
    percentile_spread,
)
from cellscan.recordings.drivers.errors import DriverError, import_extra
from cellscan.recordings.models.robot import JointLimit, RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory

IRB2600_JOINTS: tuple[str, ...] = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
"""Joint names of the IRB 2600 model (controller axes 1-6, in order)."""

EGM_MAX_RATE_HZ = 250.0
"""Fastest EGM cycle (4 ms)."""

RWS_EGM_TOLERANCE_DEG = 1.0
"""Largest difference between the RWS joint target and the EGM feedback accepted at ``start``."""

EGM_CYCLE_MS = 4
"""The EGM cycle; ``\\SampleRate`` is a multiple of it."""

SERVICE_PORT_HOST = "192.168.125.1"
"""The IRC5 service port's fixed address (for RobotStudio and maintenance, not for RWS clients)."""

PERIOD_TOLERANCE = 0.25
"""Accepted relative difference between the measured EGM packet period and ``1 / rate_hz``."""

_POLL_S = 0.05  # EGM receive timeout: bounds how long stop() waits for the streaming thread
_EXTRA = "abb"
_END = object()  # end-of-trajectory marker in the sample queue

FloatArray = npt.NDArray[np.float64]


# --------------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class AbbConfig:
    """Connection and streaming settings; validated on construction.

    Attributes:
        rws_url: Base URL of the controller's RWS on its WAN port, e.g. ``http://10.0.0.20`` (no default:
            the WAN address is the site's; the service port 192.168.125.1 is refused).
        egm_port: Local UDP port the controller's EGM (UDPUC) device sends to.
        username: RWS user.
        password: RWS password (kept out of ``repr``).
        joint_names: Joint names in controller axis order; the order of every :class:`JointSample`.
        rate_hz: Rate the trajectory is resampled at; match the RAPID ``\\SampleRate`` (4 ms = 250 Hz).
        timeout_s: How long EGM may stay silent while streaming before it is an error.
        settle_s: How long joint states keep coming after the last target, while the arm settles.
        start_tolerance_rad: Largest distance between the trajectory's start and the arm's position.
        max_speed_deg_s: The EGM speed cap, the RAPID ``EGMActJoint \\MaxSpeedDeviation`` (deg/s);
            trajectories faster than it are refused.
        rws_timeout_s: Timeout of every RWS request.
        start_timeout_s: How long ``start`` waits for the first EGM packet after raising the flag.
        operation_modes: Accepted RWS operation modes (AUTO: manual reduced speed caps the TCP at
            250 mm/s and lets RWS write no RAPID variable without remote mastership).
        rapid_task: RAPID task of the EGM module.
        run_flag: RAPID ``PERS bool`` that starts (TRUE) and ends (FALSE) the EGM motion.
        clock_sync_packets: EGM packets ``start`` measures the controller clock on.
    """

    rws_url: str
    egm_port: int = 6510
    username: str = "Default User"
    password: str = field(default="robotics", repr=False)
    joint_names: tuple[str, ...] = IRB2600_JOINTS
    rate_hz: float = 250.0
    timeout_s: float = 2.0
    settle_s: float = 0.2
    start_tolerance_rad: float = 0.01
    max_speed_deg_s: float = 20.0
    rws_timeout_s: float = 5.0
    start_timeout_s: float = 10.0
    operation_modes: tuple[str, ...] = ("AUTO",)
    rapid_task: str = "T_ROB1"
    run_flag: str = "cellscan_egm_run"
    clock_sync_packets: int = 50

    def __post_init__(self) -> None:
        validate_abb_config(self)


def validate_abb_config(config: AbbConfig) -> None:
    """Check an :class:`AbbConfig`.

    Raises:
        DriverError: A setting is out of range.
    """
    url = urlsplit(config.rws_url)
    if url.scheme not in ("http", "https") or not url.hostname:
        raise DriverError(f"abb: rws_url is {config.rws_url!r}; expected http://<controller address>")
    if url.hostname == SERVICE_PORT_HOST:
        raise DriverError(
            f"abb: rws_url {config.rws_url} is the IRC5 service port; abb-robot-client requires the WAN "
            "port: give the address configured on the controller's WAN port"
        )
    if not 1 <= config.egm_port <= 65535:
        raise DriverError(f"abb: egm_port is {config.egm_port}; expected 1 to 65535")
    names = config.joint_names
    if len(names) != 6 or len(set(names)) != 6 or not all(names):
        raise DriverError(f"abb: joint_names are {list(names)}; expected six distinct names (axes 1-6)")
    if not 0 < config.rate_hz <= EGM_MAX_RATE_HZ:
        raise DriverError(f"abb: rate_hz is {config.rate_hz}; expected above 0 and at most {EGM_MAX_RATE_HZ}")
    cycles = 1000.0 / config.rate_hz / EGM_CYCLE_MS
    if abs(cycles - round(cycles)) > 1e-9:
        raise DriverError(
            f"abb: rate_hz is {config.rate_hz}, a period of {1000.0 / config.rate_hz:g} ms; expected a "
            f"multiple of the {EGM_CYCLE_MS} ms EGM cycle (250, 125, 83.33... Hz)"
        )
    for name in ("timeout_s", "settle_s", "start_tolerance_rad"):
        value = getattr(config, name)
        if not value >= 0 or (name == "timeout_s" and value == 0):
            raise DriverError(f"abb: {name} is {value}; expected a positive number")
    for name in ("max_speed_deg_s", "rws_timeout_s", "start_timeout_s"):
        value = getattr(config, name)
        if not value > 0:
            raise DriverError(f"abb: {name} is {value}; expected a positive number")
    if config.clock_sync_packets < 2:
        raise DriverError(f"abb: clock_sync_packets is {config.clock_sync_packets}; expected at least 2")
    if not config.operation_modes:
        raise DriverError("abb: operation_modes is empty; expected the accepted modes, e.g. ('AUTO',)")


# --------------------------------------------------------------------------------------------------
# Units and stamping


def deg_to_rad(deg: npt.ArrayLike) -> FloatArray:
    """ABB axis angles (degrees) to model joint positions (radians)."""
    return np.deg2rad(np.asarray(deg, dtype=np.float64))


def rad_to_deg(rad: npt.ArrayLike) -> FloatArray:
    """Model joint positions (radians) to ABB axis angles (degrees)."""
    return np.rad2deg(np.asarray(rad, dtype=np.float64))


def egm_sample(joint_angles_deg: Any, stamp_ns: int, joint_names: Sequence[str]) -> JointSample:
    """Build a :class:`JointSample` from EGM feedback.

    Args:
        joint_angles_deg: ``EGMRobotState.joint_angles`` (degrees; ``None`` when the packet has none).
        stamp_ns: Host monotonic time the packet was received, ns.
        joint_names: The driver's joint names (their count is checked).

    Raises:
        DriverError: The packet carries no joint feedback or the wrong number of axes.
    """
    if joint_angles_deg is None:
        raise DriverError("abb: EGM packet carries no joint feedback; the RAPID side must use EGMActJoint")
    deg = np.asarray(joint_angles_deg, dtype=np.float64).ravel()
    if deg.shape != (len(joint_names),):
        raise DriverError(f"abb: EGM feedback has {deg.size} joint angles; expected {len(joint_names)}")
    return JointSample(stamp_ns=int(stamp_ns), positions=deg_to_rad(deg))


# --------------------------------------------------------------------------------------------------
# Trajectory checks


def order_trajectory(trajectory: JointTrajectory, joint_names: Sequence[str]) -> JointTrajectory:
    """Reorder a trajectory's columns into the driver's joint order.

    Raises:
        DriverError: The trajectory's joints are not exactly the driver's joints.
    """
    names = list(joint_names)
    have = list(trajectory.joint_names)
    if sorted(have) != sorted(names) or len(set(have)) != len(have):
        missing = [n for n in names if n not in have]
        extra = [n for n in have if n not in names]
        raise DriverError(
            f"trajectory: joint names {have} do not match the robot's {names}; "
            f"missing {missing}, unexpected {extra}"
        )
    columns = [have.index(n) for n in names]
    return JointTrajectory(tuple(names), trajectory.t_s, trajectory.positions[:, columns])


def validate_trajectory(
    trajectory: JointTrajectory,
    limits: Mapping[str, JointLimit],
    joint_names: Sequence[str],
    max_speed_rad_s: float | None = None,
) -> JointTrajectory:
    """Check a trajectory against joint names, position/velocity limits and the EGM speed cap.

    The trajectory is linear between waypoints, so positions peak at waypoints and each segment moves
    at one constant velocity: checking waypoints and segments is exact. The earliest violation is
    reported.

    Args:
        trajectory: The trajectory to execute.
        limits: Limits per joint name (``RobotModel.limits``).
        joint_names: The driver's joint names.
        max_speed_rad_s: The EGM speed cap (``\\MaxSpeedDeviation``), every joint; ``None``: none.

    Returns:
        The trajectory with columns in ``joint_names`` order.

    Raises:
        DriverError: Names differ, a joint has no limits, or a limit is exceeded.
    """
    ordered = order_trajectory(trajectory, joint_names)
    unknown = [n for n in ordered.joint_names if n not in limits]
    if unknown:
        raise DriverError(f"trajectory: the robot model has no limits for joints {unknown}")
    problems = [
        p
        for j, name in enumerate(ordered.joint_names)
        if (p := _joint_problem(ordered, j, limits[name], max_speed_rad_s))
    ]
    if problems:
        raise DriverError(min(problems)[1])
    return ordered


def _joint_problem(
    trajectory: JointTrajectory, j: int, limit: JointLimit, cap_rad_s: float | None
) -> tuple[float, str] | None:
    name, t, q = trajectory.joint_names[j], trajectory.t_s, trajectory.positions[:, j]
    found: list[tuple[float, str]] = []
    outside = np.flatnonzero((q < limit.lower) | (q > limit.upper))
    if outside.size:
        i = int(outside[0])
        found.append(
            (
                float(t[i]),
                f"trajectory: {name} at t={t[i]:.3f} s is {q[i]:.4f} rad, outside its limits "
                f"[{limit.lower:.4f}, {limit.upper:.4f}] rad",
            )
        )
    speed = np.abs(np.diff(q) / np.diff(t))
    # A planner that clamps to the limit lands on it up to rounding; that is not a violation.
    fast = np.flatnonzero(speed > limit.velocity * (1 + 1e-9))
    if fast.size:
        i = int(fast[0])
        found.append(
            (
                float(t[i]),
                f"trajectory: {name} between t={t[i]:.3f} s and t={t[i + 1]:.3f} s moves at "
                f"{speed[i]:.4f} rad/s, above its velocity limit {limit.velocity:.4f} rad/s",
            )
        )
    elif cap_rad_s is not None and (capped := np.flatnonzero(speed > cap_rad_s * (1 + 1e-9))).size:
        i = int(capped[0])
        found.append(
            (
                float(t[i]),
                f"trajectory: {name} between t={t[i]:.3f} s and t={t[i + 1]:.3f} s moves at "
                f"{speed[i]:.4f} rad/s, above the EGM speed cap {cap_rad_s:.4f} rad/s "
                f"(EGMActJoint \\MaxSpeedDeviation:={np.rad2deg(cap_rad_s):g} deg/s; raise it there and in "
                "max_speed_deg_s together, or slow the trajectory)",
            )
        )
    return min(found) if found else None


def check_start(
    first: FloatArray, current: FloatArray, joint_names: Sequence[str], tolerance_rad: float
) -> None:
    """Refuse a trajectory that does not start where the arm is (EGM would jump to it).

    Raises:
        DriverError: A joint's start is more than ``tolerance_rad`` from its current position.
    """
    gap = np.abs(np.asarray(first, dtype=np.float64) - np.asarray(current, dtype=np.float64))
    j = int(np.argmax(gap))
    if gap[j] > tolerance_rad:
        raise DriverError(
            f"trajectory: {joint_names[j]} starts at {first[j]:.4f} rad but the arm is at "
            f"{current[j]:.4f} rad ({gap[j]:.4f} rad apart, tolerance {tolerance_rad:.4f} rad); "
            "move the arm to the start first"
        )


# --------------------------------------------------------------------------------------------------
# Resampling


@dataclass(frozen=True)
class TargetPlan:
    """Joint targets at a fixed rate, the stream EGM sends.

    Attributes:
        rate_hz: Target rate.
        t_s: (K,) target times from the trajectory's start, seconds (``k / rate_hz``, then the end).
        positions: (K, J) joint targets, radians.
        velocities: (K, J) joint velocity references, rad/s (zero at the end: the arm stops there).
    """

    rate_hz: float
    t_s: FloatArray
    positions: FloatArray
    velocities: FloatArray

    @property
    def duration_s(self) -> float:
        """Time of the last target."""
        return float(self.t_s[-1])

    def index_at(self, elapsed_s: float) -> int:
        """Index of the target due ``elapsed_s`` after the start (the latest with ``t_s <= elapsed_s``)."""
        k = int(np.searchsorted(self.t_s, elapsed_s, side="right")) - 1
        return min(max(k, 0), len(self.t_s) - 1)


def resample_targets(trajectory: JointTrajectory, rate_hz: float) -> TargetPlan:
    """Sample a trajectory at ``rate_hz`` from its first to its last waypoint (the last one included).

    Velocities are the slopes of the trajectory segment each target lies on.

    Raises:
        DriverError: ``rate_hz`` is not positive.
    """
    if not rate_hz > 0:
        raise DriverError(f"abb: rate_hz is {rate_hz}; expected a positive rate")
    duration = trajectory.duration_s
    count = int(np.floor(duration * rate_hz + 1e-9)) + 1
    t = np.arange(count, dtype=np.float64) / rate_hz
    if duration - t[-1] > 1e-9:
        t = np.append(t, duration)
    absolute = trajectory.t_s[0] + t
    positions = np.asarray(trajectory.at(absolute), dtype=np.float64)
    slopes = np.diff(trajectory.positions, axis=0) / np.diff(trajectory.t_s)[:, None]
    segment = np.clip(np.searchsorted(trajectory.t_s, absolute, side="right") - 1, 0, len(slopes) - 1)
    velocities = slopes[segment]
    velocities[-1] = 0.0
    return TargetPlan(rate_hz=rate_hz, t_s=t, positions=positions, velocities=velocities)


# --------------------------------------------------------------------------------------------------
# The driver


def egm_time_ns(robot_message: Any) -> int | None:
    """The controller's clock in an EGM packet (``feedBack.time``), ns; ``None`` where it is missing.

    Args:
        robot_message: ``EGMRobotState.robot_message``, an ``EgmRobot`` protobuf message.
    """
    if robot_message is None or not robot_message.HasField("feedBack"):
        return None
    feedback = robot_message.feedBack
    if not feedback.HasField("time"):
        return None
    return int(feedback.time.sec) * 1_000_000_000 + int(feedback.time.usec) * 1_000


def egm_stopped(robot_message: Any) -> bool:
    """True when an EGM packet reports the motion-control interface stopped (``mciState``)."""
    if robot_message is None or not robot_message.HasField("mciState"):
        return False
    return bool(robot_message.mciState.state == robot_message.mciState.MCI_STOPPED)


def call_with_timeout(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Run a blocking call with a deadline (abb-robot-client's RWS requests have none).

    The call runs in a daemon thread; one that never returns is left behind rather than blocking.

    Raises:
        DriverError: The call took longer than ``timeout_s`` (naming ``what``).
        Exception: Whatever the call raised.
    """
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["value"] = fn()
        except BaseException as exc:  # re-raised in the caller's thread
            result["error"] = exc

    thread = threading.Thread(target=run, name="abb-rws", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        raise DriverError(f"abb: {what} did not answer within {timeout_s} s; is the controller hanging?")
    if "error" in result:
        raise result["error"]
    return result.get("value")


class AbbRobot(RobotDriver):
    """An IRB 2600 driven over EGM joint streaming.

    Args:
        config: Connection settings (the controller's WAN-port URL; EGM on UDP 6510 at 250 Hz).
        model: Robot model whose limits trajectories are checked against (default: the built-in IRB 2600).
        clock: Host monotonic clock in ns (replaceable for tests).

    Raises:
        DriverError: abb-robot-client is not installed, or the config's joints are not in the model.
    """

    def __init__(
        self,
        config: AbbConfig,
        model: RobotModel | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._config = config
        self._rws_module: Any = import_extra("abb_robot_client.rws", _EXTRA)
        self._egm_module: Any = import_extra("abb_robot_client.egm", _EXTRA)
        self._model = RobotModel.builtin() if model is None else model
        self._limits = self._model.limits
        missing = [n for n in self._config.joint_names if n not in self._limits]
        if missing:
            raise DriverError(f"abb: joints {missing} are not in the robot model ({self._model.source})")
        self._clock = clock
        self._rws: Any = None
        self._egm: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._samples: queue.Queue[Any] = queue.Queue()
        self._plan: TargetPlan | None = None
        self._plan_start_ns = 0
        self._active = False
        self._failure: DriverError | None = None
        self._latest: JointSample | None = None
        self._motors_on = False
        self._hold = np.zeros(len(self._config.joint_names))
        self._mapper = DeviceClockMapper()
        self._clock_info = ClockInfo(timebase=HOST_MONOTONIC, source="EGM, not yet started")
        self._controller: dict[str, str] = {}

    @property
    def config(self) -> AbbConfig:
        """The connection settings."""
        return self._config

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in controller axis order."""
        return self._config.joint_names

    @property
    def clock_info(self) -> ClockInfo:
        """Host-monotonic stamps mapped from the controller clock, as measured at ``start``."""
        offset = self._mapper.offset_ns
        if offset is None or self._clock_info.device_offset_ns is None:
            return self._clock_info
        drift = (offset - self._clock_info.device_offset_ns) / 1e6
        note = f"controller-to-host offset now {drift:+.3f} ms from its value at start"
        return dataclasses.replace(self._clock_info, notes=(*self._clock_info.notes, note))

    @property
    def controller(self) -> dict[str, str]:
        """What RWS reported at ``start`` (controller state, operation mode, RAPID state)."""
        return dict(self._controller)

    # ----------------------------------------------------------------------------------------------
    # Lifecycle

    def start(self) -> None:
        """Check the controller over RWS, raise the EGM flag, check the EGM clock, start streaming.

        The arm holds its position (the driver answers every packet with it) until :meth:`execute`.

        Raises:
            DriverError: The controller is unreachable or hangs, motors off, not in AUTO, RAPID stopped or
                without the flag, EGM silent, or its clock inconsistent with ``rate_hz``.
        """
        if self._thread is not None:
            return
        rws_deg = self._check_controller()
        try:
            egm = self._open_egm()
            try:
                self._set_flag(True)
                first = self._first_sample(egm)
                self._check_feedback(first, rws_deg)
                self._egm, self._latest, self._hold = egm, first, first.positions.copy()
                self._sync_clock()
            except DriverError:
                self._egm = None
                self._end_egm(egm)
                raise
        except DriverError:
            self._close_rws()
            raise
        self._stop.clear()
        self._failure = None
        self._thread = threading.Thread(target=self._run, name="abb-egm", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming, end EGM cleanly and close the connections (safe to call twice).

        The flag is lowered over RWS, so that RAPID ends ``EGMRunJoint`` with ``EGMStop``; the driver
        holds the arm's last target until the controller reports the motion stopped (or
        ``timeout_s`` passes), and only then closes the EGM socket.
        """
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join(timeout=self._config.timeout_s + 1.0)
        egm, self._egm = self._egm, None
        if egm is not None:
            self._end_egm(egm)
        self._close_rws()

    # ----------------------------------------------------------------------------------------------
    # Motion

    def execute(self, trajectory: JointTrajectory) -> None:
        """Validate a trajectory and start streaming it (returns at once).

        Raises:
            DriverError: Not started, still executing, a limit, speed-cap or name problem, motors off, or
                the trajectory does not start at the arm's position.
        """
        if self._thread is None:
            raise DriverError("abb: execute() needs a started robot; call start() first")
        ordered = validate_trajectory(
            trajectory, self._limits, self._config.joint_names, math.radians(self._config.max_speed_deg_s)
        )
        plan = resample_targets(ordered, self._config.rate_hz)
        with self._lock:
            if self._failure is not None:
                raise self._failure
            if self._plan is not None:
                raise DriverError("abb: a trajectory is still executing; wait for joint_states() to end")
            if not self._motors_on:
                raise DriverError("abb: the controller reports motors off; switch them on before execute()")
            assert self._latest is not None  # set by start()
            check_start(
                plan.positions[0], self._latest.positions, self.joint_names, self._config.start_tolerance_rad
            )
            _drain(self._samples)  # states and the end marker of an earlier, unread trajectory
            self._plan, self._plan_start_ns, self._active = plan, self._clock(), True

    def joint_states(self) -> Iterator[JointSample]:
        """Yield EGM joint states from ``execute`` until the trajectory has run and settled.

        Raises:
            DriverError: EGM failed while streaming.
        """
        while self._active:
            try:
                item = self._samples.get(timeout=self._config.timeout_s + 1.0)
            except queue.Empty:
                continue  # the streaming thread ends the plan itself, even on failure
            if item is _END:
                self._active = False
                break
            yield item
        if self._failure is not None:
            raise self._failure

    # ----------------------------------------------------------------------------------------------
    # RWS

    def _rws_call(self, what: str, method: str, *args: Any) -> Any:
        url = self._config.rws_url
        try:
            return call_with_timeout(
                lambda: getattr(self._rws, method)(*args), self._config.rws_timeout_s, f"RWS {what} at {url}"
            )
        except DriverError:
            raise
        except Exception as exc:  # requests, ABBException and plain Exception: any of them means "no RWS"
            raise DriverError(
                f"abb: RWS {what} at {url} failed ({_one_line(exc)}); check the user and password, and that "
                "the controller runs RobotWare 6 (abb-robot-client's RWS speaks RWS 1.0)"
            ) from exc

    def _check_controller(self) -> FloatArray:
        config = self._config
        url = config.rws_url
        _check_reachable(url, config.rws_timeout_s)
        self._rws = self._rws_module.RWS(url, config.username, config.password)
        try:
            ctrl_state = str(self._rws_call("controller state", "get_controller_state"))
            mode = str(self._rws_call("operation mode", "get_operation_mode"))
            exec_state = str(self._rws_call("execution state", "get_execution_state").ctrlexecstate)
            robax_deg = np.asarray(self._rws_call("joint target", "get_jointtarget").robax, dtype=np.float64)
            self._controller = {"state": ctrl_state, "operation_mode": mode, "rapid": exec_state}
            if ctrl_state != "motoron":
                raise DriverError(
                    f"abb: controller at {url} is in state {ctrl_state!r}; switch the motors on"
                )
            if mode not in config.operation_modes:
                raise DriverError(
                    f"abb: controller at {url} is in operation mode {mode}; expected "
                    f"{' or '.join(config.operation_modes)} (manual reduced speed caps the TCP at 250 mm/s, "
                    "so EGM would lag the trajectory, and RWS may not write RAPID variables): turn the mode "
                    "key to AUTO"
                )
            if exec_state != "running":
                raise DriverError(
                    f"abb: RAPID on {url} is {exec_state!r}; start the cellscan EGM module "
                    "(capture --write-rapid)"
                )
            self._check_flag()
        except DriverError:
            self._close_rws()
            raise
        return robax_deg

    def _check_flag(self) -> None:
        config = self._config
        where = f"{config.rapid_task}/{config.run_flag}"
        try:
            value = str(
                self._rws_call(f"read of {where}", "get_rapid_variable", config.run_flag, config.rapid_task)
            )
        except DriverError as exc:
            raise DriverError(
                f"abb: RAPID has no PERS bool {where} ({exc}); load the module written by "
                "`cellscan capture --write-rapid` into that task"
            ) from exc
        if value.upper() not in ("TRUE", "FALSE"):
            raise DriverError(f"abb: RAPID {where} is {value!r}; expected a PERS bool")

    def _set_flag(self, on: bool) -> None:
        config = self._config
        self._rws_call(
            f"write of {config.rapid_task}/{config.run_flag}",
            "set_rapid_variable",
            config.run_flag,
            "TRUE" if on else "FALSE",
            config.rapid_task,
        )

    def _close_rws(self) -> None:
        rws, self._rws = self._rws, None
        if rws is not None:
            # Controllers allow few RWS sessions: close this one (its logout may hang: bounded).
            with contextlib.suppress(Exception):
                call_with_timeout(rws.close, self._config.rws_timeout_s, "RWS logout")

    # ----------------------------------------------------------------------------------------------
    # EGM

    def _open_egm(self) -> Any:
        try:
            return self._egm_module.EGM(port=self._config.egm_port)
        except OSError as exc:
            raise DriverError(
                f"abb: cannot listen for EGM on UDP port {self._config.egm_port} ({exc})"
            ) from exc

    def _first_sample(self, egm: Any) -> JointSample:
        port, timeout = self._config.egm_port, self._config.start_timeout_s
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ok, state = egm.receive_from_robot(timeout=_POLL_S)
            if ok:
                self._motors_on = bool(state.motors_on)
                return egm_sample(state.joint_angles, self._stamp(state, self._clock()), self.joint_names)
        raise DriverError(
            f"abb: no EGM packet on UDP port {port} within {timeout} s of raising {self._config.run_flag}; "
            f"the controller's UDPUC device must send to this host's address on port {port} while RAPID runs "
            "EGMRunJoint"
        )

    def _check_feedback(self, first: JointSample, rws_deg: FloatArray) -> None:
        egm_deg = rad_to_deg(first.positions)
        gap = float(np.max(np.abs(egm_deg - rws_deg[: egm_deg.size])))
        # Guards against a second robot's EGM device sending to this port.
        if gap > RWS_EGM_TOLERANCE_DEG:
            raise DriverError(
                f"abb: EGM feedback on UDP port {self._config.egm_port} differs from the RWS joint target of "
                f"{self._config.rws_url} by {gap:.2f} deg; is another controller sending to this port?"
            )

    def _stamp(self, state: Any, now_ns: int) -> int:
        device_ns = egm_time_ns(getattr(state, "robot_message", None))
        return now_ns if device_ns is None else self._mapper.map(device_ns, now_ns)

    def _sync_clock(self) -> None:
        """Measure the controller clock against the host while holding the arm, and check it."""
        config = self._config
        self._mapper = DeviceClockMapper()
        devices: list[int] = []
        arrivals: list[int] = []
        deadline = time.monotonic() + config.timeout_s + config.clock_sync_packets / config.rate_hz
        while len(arrivals) < config.clock_sync_packets:
            if time.monotonic() > deadline:
                raise DriverError(
                    f"abb: EGM went silent on UDP port {config.egm_port} after {len(arrivals)} packets while "
                    "checking the controller clock"
                )
            ok, state = self._egm.receive_from_robot(timeout=_POLL_S)
            if not ok:
                continue
            now = self._clock()
            self._send(self._hold, np.zeros_like(self._hold))
            device = egm_time_ns(getattr(state, "robot_message", None))
            if device is not None:
                devices.append(device)
                self._mapper.map(device, now)
            arrivals.append(now)
        self._clock_info = self._describe_clock(devices, arrivals)
        check_lag("robot", self._clock_info)

    def _describe_clock(self, devices: list[int], arrivals: list[int]) -> ClockInfo:
        config = self._config
        if len(devices) < len(arrivals):
            return ClockInfo(
                timebase=HOST_MONOTONIC,
                source="host receive time of each EGM packet (the packets carry no feedBack.time)",
                samples=len(arrivals),
                spread_ns=percentile_spread(np.diff(arrivals).tolist()),
                notes=("stamps carry the millisecond jitter of the host's packet reads",),
            )
        period_ms = median_ns(np.diff(devices).tolist()) / 1e6
        expected_ms = 1000.0 / config.rate_hz
        if abs(period_ms - expected_ms) > PERIOD_TOLERANCE * expected_ms:
            raise DriverError(
                f"abb: EGM packets come every {period_ms:.1f} ms by the controller clock, but rate_hz "
                f"{config.rate_hz:g} expects {expected_ms:g} ms; set EGMActJoint "
                f"\\SampleRate:={expected_ms:g} or rate_hz to match"
            )
        if np.any(np.diff(devices) <= 0):
            raise DriverError(
                "abb: the controller clock in EGM feedBack.time does not advance between packets"
            )
        offset = self._mapper.offset_ns
        assert offset is not None
        lags = [a - (d + offset) for a, d in zip(arrivals, devices, strict=True)]
        return ClockInfo(
            timebase=HOST_MONOTONIC,
            source="controller clock (EGM feedBack.time) mapped to the host monotonic clock by the least "
            "arrival-minus-controller difference over 2 s",
            samples=len(devices),
            latency_ns=median_ns(lags),
            spread_ns=percentile_spread(lags),
            device_offset_ns=offset,
        )

    def _end_egm(self, egm: Any) -> None:
        """Lower the flag, hold until the controller reports EGM stopped, then close the socket."""
        with contextlib.suppress(DriverError):
            self._set_flag(False)
            deadline = time.monotonic() + self._config.timeout_s
            while time.monotonic() < deadline:
                ok, state = egm.receive_from_robot(timeout=_POLL_S)
                if not ok:
                    continue
                if egm_stopped(getattr(state, "robot_message", None)) or not state.rapid_running:
                    break
                # Hold where the arm is: never a target it has not reported.
                measured = np.asarray(state.joint_angles, dtype=np.float64)
                egm.send_to_robot(measured, speed_ref=np.zeros_like(measured))
        egm.close()

    # ----------------------------------------------------------------------------------------------
    # The streaming thread

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # hand every failure to execute()/joint_states() in the caller's thread
            error = (
                exc
                if isinstance(exc, DriverError)
                else DriverError(f"abb: EGM streaming failed ({_one_line(exc)})")
            )
            with self._lock:
                self._failure = error
        finally:
            self._end_plan()

    def _loop(self) -> None:
        timeout_ns = round(self._config.timeout_s * 1e9)
        last_packet = self._clock()
        while not self._stop.is_set():
            ok, state = self._egm.receive_from_robot(timeout=_POLL_S)
            now = self._clock()
            if ok:
                last_packet = now
                self._on_packet(state, now)
            elif now - last_packet > timeout_ns:
                raise DriverError(
                    f"abb: EGM stopped: no packet on UDP port {self._config.egm_port} "
                    f"for {self._config.timeout_s} s"
                )

    def _on_packet(self, state: Any, now_ns: int) -> None:
        sample = egm_sample(state.joint_angles, self._stamp(state, now_ns), self.joint_names)
        with self._lock:
            self._latest, self._motors_on = sample, bool(state.motors_on)
            plan, start_ns = self._plan, self._plan_start_ns
        if plan is None:
            self._send(self._hold, np.zeros_like(self._hold))
            return
        elapsed = (now_ns - start_ns) / 1e9
        if not state.motors_on:
            raise DriverError(f"abb: motors switched off {elapsed:.3f} s into the trajectory")
        k = plan.index_at(elapsed)
        self._send(plan.positions[k], plan.velocities[k])
        self._samples.put(sample)
        if elapsed >= plan.duration_s + self._config.settle_s:
            self._hold = plan.positions[-1].copy()
            self._end_plan()

    def _send(self, positions: FloatArray, velocities: FloatArray) -> None:
        if not self._egm.send_to_robot(rad_to_deg(positions), speed_ref=rad_to_deg(velocities)):
            raise DriverError(f"abb: sending an EGM target on UDP port {self._config.egm_port} failed")

    def _end_plan(self) -> None:
        with self._lock:
            ended, self._plan = self._plan is not None, None
        if ended:
            self._samples.put(_END)


def _check_reachable(url: str, timeout_s: float) -> None:
    # A TCP probe first turns a wrong address into a quick, clear error.
    parts = urlsplit(url)
    port = parts.port or (443 if parts.scheme == "https" else 80)
    try:
        with socket.create_connection((parts.hostname or "", port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise DriverError(
            f"abb: controller at {url} is not reachable ({_one_line(exc)}); check the Ethernet link to the "
            "controller (its WAN port, as abb-robot-client recommends) and rws_url"
        ) from exc


def _drain(samples: queue.Queue[Any]) -> None:
    with contextlib.suppress(queue.Empty):
        while True:
            samples.get_nowait()


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0][:200]}" if text else type(exc).__name__
