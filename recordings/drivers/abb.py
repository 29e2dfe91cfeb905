"""ABB IRB 2600 on an IRC5 controller through ``abb-robot-client`` (extra ``cellscan[abb]``).

Two channels: RWS (Robot Web Services, HTTP on the controller's WAN port) checks at ``start`` that the
controller is reachable, the motors are on and RAPID is running; EGM (Externally Guided Motion, UDP)
carries the motion. The controller sends an EGM packet every cycle (up to 250 Hz) with the measured
axis angles; the driver answers each packet with the joint target due at that moment, so the control
loop is paced by the robot. The RAPID side must run ``EGMActJoint``/``EGMRunJoint`` (see the README).

Units: ABB reports and takes axis angles in **degrees**, in the controller's axis convention. The
ROS-Industrial IRB 2600 URDF that ``RobotModel`` loads uses the same zero
and positive direction per axis (ROS-Industrial's ``abb_driver`` converts with a plain deg-rad scale for
this serial-link arm), so the conversion here is ``rad = deg * pi / 180`` and nothing else.

Clock: joint states are stamped with ``time.monotonic_ns()`` when their EGM packet is received (ns on
the host monotonic clock, UDP latency included). The EGM header's own ``tm`` is ms-resolution and on the
controller clock, so it is not used; the camera driver puts its frames on the same host clock.

The library is imported when :class:`AbbRobot` is constructed, never at module import.
"""

from __future__ import annotations

import contextlib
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
from cellscan.recordings.drivers.errors import DriverError, import_extra
from cellscan.recordings.models.robot import JointLimit, RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory

IRB2600_JOINTS: tuple[str, ...] = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
"""Joint names of the IRB 2600 model (controller axes 1-6, in order)."""

EGM_MAX_RATE_HZ = 250.0
"""Fastest EGM cycle (4 ms)."""

RWS_EGM_TOLERANCE_DEG = 1.0
"""Largest difference between the RWS joint target and the EGM feedback accepted at ``start``."""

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
        rws_url: Base URL of the controller's RWS (WAN port), e.g. ``http://192.168.125.1``.
        egm_port: Local UDP port the controller's EGM (UDPUC) device sends to.
        username: RWS user.
        password: RWS password (kept out of ``repr``).
        joint_names: Joint names in controller axis order; the order of every :class:`JointSample`.
        rate_hz: Rate the trajectory is resampled at; match the RAPID ``\\SampleRate`` (4 ms = 250 Hz).
        timeout_s: How long EGM may stay silent (at start, and while streaming) before it is an error.
        settle_s: How long joint states keep coming after the last target, while the arm settles.
        start_tolerance_rad: Largest distance between the trajectory's start and the arm's position.
    """

    rws_url: str = "http://192.168.125.1"
    egm_port: int = 6510
    username: str = "Default User"
    password: str = field(default="robotics", repr=False)
    joint_names: tuple[str, ...] = IRB2600_JOINTS
    rate_hz: float = 250.0
    timeout_s: float = 2.0
    settle_s: float = 0.2
    start_tolerance_rad: float = 0.01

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
    if not 1 <= config.egm_port <= 65535:
        raise DriverError(f"abb: egm_port is {config.egm_port}; expected 1 to 65535")
    names = config.joint_names
    if len(names) != 6 or len(set(names)) != 6 or not all(names):
        raise DriverError(f"abb: joint_names are {list(names)}; expected six distinct names (axes 1-6)")
    if not 0 < config.rate_hz <= EGM_MAX_RATE_HZ:
        raise DriverError(f"abb: rate_hz is {config.rate_hz}; expected above 0 and at most {EGM_MAX_RATE_HZ}")
    for name in ("timeout_s", "settle_s", "start_tolerance_rad"):
        value = getattr(config, name)
        if not value >= 0 or (name == "timeout_s" and value == 0):
            raise DriverError(f"abb: {name} is {value}; expected a positive number")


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
    trajectory: JointTrajectory, limits: Mapping[str, JointLimit], joint_names: Sequence[str]
) -> JointTrajectory:
    """Check a trajectory against joint names and position/velocity limits.

    The trajectory is linear between waypoints, so positions peak at waypoints and each segment moves
    at one constant velocity: checking waypoints and segments is exact. The earliest violation is
    reported.

    Args:
        trajectory: The trajectory to execute.
        limits: Limits per joint name (``RobotModel.limits``).
        joint_names: The driver's joint names.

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
        p for j, name in enumerate(ordered.joint_names) if (p := _joint_problem(ordered, j, limits[name]))
    ]
    if problems:
        raise DriverError(min(problems)[1])
    return ordered


def _joint_problem(trajectory: JointTrajectory, j: int, limit: JointLimit) -> tuple[float, str] | None:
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


class AbbRobot(RobotDriver):
    """An IRB 2600 driven over EGM joint streaming.

    Args:
        config: Connection settings (defaults: controller at 192.168.125.1, EGM on UDP 6510, 250 Hz).
        model: Robot model whose limits trajectories are checked against (default: the built-in IRB 2600).
        clock: Host monotonic clock in ns (replaceable for tests).

    Raises:
        DriverError: abb-robot-client is not installed, or the config's joints are not in the model.
    """

    def __init__(
        self,
        config: AbbConfig | None = None,
        model: RobotModel | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._config = AbbConfig() if config is None else config
        self._rws_module: Any = import_extra("abb_robot_client.rws", _EXTRA)
        self._egm_module: Any = import_extra("abb_robot_client.egm", _EXTRA)
        self._model = RobotModel.builtin() if model is None else model
        self._limits = self._model.limits
        missing = [n for n in self._config.joint_names if n not in self._limits]
        if missing:
            raise DriverError(f"abb: joints {missing} are not in the robot model ({self._model.source})")
        self._clock = clock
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

    @property
    def config(self) -> AbbConfig:
        """The connection settings."""
        return self._config

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in controller axis order."""
        return self._config.joint_names

    # ----------------------------------------------------------------------------------------------
    # Lifecycle

    def start(self) -> None:
        """Check the controller over RWS, wait for EGM feedback and start the streaming thread.

        Raises:
            DriverError: The controller is unreachable, motors off, RAPID stopped, or EGM silent.
        """
        if self._thread is not None:
            return
        rws_deg = self._check_controller()
        egm = self._open_egm()
        try:
            first = self._first_sample(egm)
            self._check_feedback(first, rws_deg)
        except DriverError:
            egm.close()
            raise
        self._egm, self._latest, self._hold = egm, first, first.positions.copy()
        self._stop.clear()
        self._failure = None
        self._thread = threading.Thread(target=self._run, name="abb-egm", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming and close the EGM socket (safe to call twice).

        The arm holds its last target; the RAPID ``EGMRunJoint`` ends on its own condition or timeout.
        """
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join(timeout=self._config.timeout_s + 1.0)
        egm, self._egm = self._egm, None
        if egm is not None:
            egm.close()

    # ----------------------------------------------------------------------------------------------
    # Motion

    def execute(self, trajectory: JointTrajectory) -> None:
        """Validate a trajectory and start streaming it (returns at once).

        Raises:
            DriverError: Not started, still executing, a limit or name problem, motors off, or the
                trajectory does not start at the arm's position.
        """
        if self._thread is None:
            raise DriverError("abb: execute() needs a started robot; call start() first")
        ordered = validate_trajectory(trajectory, self._limits, self._config.joint_names)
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
    # start() steps

    def _check_controller(self) -> FloatArray:
        url = self._config.rws_url
        _check_reachable(url, self._config.timeout_s)
        rws = self._rws_module.RWS(url, self._config.username, self._config.password)
        try:
            ctrl_state = rws.get_controller_state()
            exec_state = rws.get_execution_state().ctrlexecstate
            robax_deg = np.asarray(rws.get_jointtarget().robax, dtype=np.float64)
        except Exception as exc:  # requests, ABBException and plain Exception: any of them means "no RWS"
            raise DriverError(
                f"abb: RWS request to {url} failed ({_one_line(exc)}); check the user and password, and "
                "that the controller runs RobotWare 6 (abb-robot-client speaks RWS 1.0)"
            ) from exc
        finally:
            with contextlib.suppress(Exception):
                rws.close()  # controllers allow few RWS sessions; do not keep one open
        if ctrl_state != "motoron":
            raise DriverError(f"abb: controller at {url} is in state {ctrl_state!r}; switch the motors on")
        if exec_state != "running":
            raise DriverError(f"abb: RAPID on {url} is {exec_state!r}; start the EGM joint program")
        return robax_deg

    def _open_egm(self) -> Any:
        try:
            return self._egm_module.EGM(port=self._config.egm_port)
        except OSError as exc:
            raise DriverError(
                f"abb: cannot listen for EGM on UDP port {self._config.egm_port} ({exc})"
            ) from exc

    def _first_sample(self, egm: Any) -> JointSample:
        port, timeout = self._config.egm_port, self._config.timeout_s
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ok, state = egm.receive_from_robot(timeout=_POLL_S)
            if ok:
                self._motors_on = bool(state.motors_on)
                return egm_sample(state.joint_angles, self._clock(), self.joint_names)
        raise DriverError(
            f"abb: no EGM packet on UDP port {port} within {timeout} s; the controller's UDPUC device must "
            f"send to this host's address on port {port} while RAPID runs EGMActJoint/EGMRunJoint"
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
        sample = egm_sample(state.joint_angles, now_ns, self.joint_names)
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
    # RWS requests carry no timeout; a TCP probe first turns a wrong address into a quick, clear error.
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
