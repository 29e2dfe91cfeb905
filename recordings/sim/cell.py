"""The simulated cell: the IRB 2600 following a trajectory, carrying a simulated D415.

Two drivers of the real interfaces share one :class:`SimulatedCell`: :class:`SimulatedRobot` publishes
the joint states a controller would report, :class:`SimulatedCamera` renders what the camera sees at
the same instants. An optional kinematic error model makes the world differ from what the recording
claims: joint offsets (true angle = reported + offset), link-length errors (each joint origin
lengthened along itself) and a time offset between the robot and camera clocks (camera stamp = robot
stamp - offset, so ``cellscan ingest --time-offset OFFSET`` undoes it). The cell records the true
poses of every frame it rendered, for the ground truth written beside the recording.

Time is virtual: ``pace="fast"`` runs as fast as the computer can, ``pace="realtime"`` sleeps so that
frames and joint states come out at the rate a real cell would produce them.
"""

from __future__ import annotations

import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cellscan.recordings.drivers.base import CameraDriver, DepthFrame, JointSample, RobotDriver
from cellscan.recordings.drivers.clocks import ClockInfo
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory
from cellscan.recordings.sim.choices import Pace
from cellscan.recordings.sim.depth_camera import DepthNoiseModel, SimulatedDepthCamera

SIMULATED = "simulated"
"""Timebase of the simulated cell: its camera and robot clocks differ only by the simulated offset."""


@dataclass(frozen=True)
class KinematicErrors:
    """How the true robot differs from its model.

    Attributes:
        joint_offsets_rad: Per joint, true angle minus reported angle.
        link_length_errors_m: Per joint, added to the length of its origin vector in the URDF.
        time_offset_s: Robot clock minus camera clock.
    """

    joint_offsets_rad: tuple[float, ...] = (0.0,) * 6
    link_length_errors_m: tuple[float, ...] = (0.0,) * 6
    time_offset_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the ground truth."""
        return asdict(self)


def perturbed_urdf(robot: RobotModel, errors: KinematicErrors) -> str:
    """The URDF of the true robot: each actuated joint's origin lengthened by its link-length error."""
    root = ET.fromstring(robot.urdf_text)
    for joint in root.iter("joint"):
        name = joint.get("name", "")
        if name not in robot.joint_names:
            continue
        error = errors.link_length_errors_m[robot.joint_names.index(name)]
        origin = joint.find("origin")
        if origin is None or error == 0.0:
            continue
        xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
        length = float(np.linalg.norm(xyz))
        if length == 0.0:
            raise RecordingContentError(f"{name}: a link-length error needs a non-zero joint origin")
        origin.set("xyz", " ".join(repr(float(v)) for v in xyz * (1.0 + error / length)))
    return ET.tostring(root, encoding="unicode")


@dataclass
class FrameTruth:
    """The truth of one rendered frame."""

    stamp_ns: int
    t_s: float
    q_true: np.ndarray
    base_T_flange: np.ndarray
    base_T_camera: np.ndarray


@dataclass
class SimulatedCell:
    """The world both simulated drivers look at.

    Attributes:
        robot: The robot model the recording reports (nominal).
        camera: The simulated depth camera (scene, intrinsics, noise).
        flange_T_camera: The true hand-eye (tool0 -> optical frame).
        errors: Kinematic error model.
        fps: Camera frame rate.
        joint_rate_hz: Joint-state rate.
        pace: Virtual-time pacing.
        start_ns: Robot-clock stamp of the trajectory's start.
    """

    robot: RobotModel
    camera: SimulatedDepthCamera
    flange_T_camera: np.ndarray
    errors: KinematicErrors = field(default_factory=KinematicErrors)
    fps: float = 30.0
    joint_rate_hz: float = 300.0
    pace: Pace = "fast"
    start_ns: int = 1_700_000_000 * 10**9
    frames: list[FrameTruth] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.true_robot = RobotModel.from_urdf_string(
            perturbed_urdf(self.robot, self.errors),
            flange_frame=self.robot.flange_frame,
            base_frame=self.robot.base_frame,
            source="simulated true robot",
        )
        self._trajectory: JointTrajectory | None = None
        self._started = threading.Event()
        self._wall0 = 0.0

    def execute(self, trajectory: JointTrajectory) -> None:
        """Start the motion: both drivers follow it from now on."""
        if tuple(trajectory.joint_names) != self.robot.joint_names:
            raise RecordingContentError(
                f"trajectory joints {list(trajectory.joint_names)} differ from the robot's "
                f"{list(self.robot.joint_names)}"
            )
        self._trajectory, self._wall0 = trajectory, time.monotonic()
        self._started.set()

    def trajectory(self) -> JointTrajectory:
        """The trajectory being executed (waits until ``execute``)."""
        self._started.wait()
        assert self._trajectory is not None
        return self._trajectory

    def wait_until(self, t_s: float) -> None:
        """In real time, sleep until trajectory time ``t_s``."""
        if self.pace == "realtime":
            delay = self._wall0 + t_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def reported(self, t_s: float) -> np.ndarray:
        """Joint positions the controller reports at trajectory time ``t_s``."""
        return self.trajectory().at(t_s)

    def render(self, t_s: float, stamp_ns: int) -> np.ndarray:
        """Render the frame seen at trajectory time ``t_s`` and record its truth."""
        q_true = self.reported(t_s) + np.asarray(self.errors.joint_offsets_rad)
        base_T_flange = self.true_robot.fk(q_true)
        base_T_camera = base_T_flange @ self.flange_T_camera
        self.frames.append(FrameTruth(stamp_ns, t_s, q_true, base_T_flange, base_T_camera))
        return self.camera.capture(base_T_camera)


class SimulatedRobot(RobotDriver):
    """The robot of a :class:`SimulatedCell`: reports joint states at ``joint_rate_hz``."""

    def __init__(self, cell: SimulatedCell) -> None:
        self.cell = cell
        self._stop = threading.Event()

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The model's joints."""
        return self.cell.robot.joint_names

    def start(self) -> None:
        """Nothing to connect."""
        self._stop.clear()

    def stop(self) -> None:
        """Stop reporting."""
        self._stop.set()

    @property
    def clock_info(self) -> ClockInfo:
        """The simulated robot clock."""
        return ClockInfo(timebase=SIMULATED, source="simulated robot clock")

    def execute(self, trajectory: JointTrajectory) -> None:
        """Start the motion."""
        self.cell.execute(trajectory)

    def joint_states(self) -> Iterator[JointSample]:
        """Joint states on the robot clock, sampled from the trajectory's start to its end."""
        trajectory = self.cell.trajectory()
        count = int(np.floor(trajectory.duration_s * self.cell.joint_rate_hz + 1e-9)) + 1
        for k in range(count):
            if self._stop.is_set():
                return
            t = trajectory.t_s[0] + k / self.cell.joint_rate_hz
            self.cell.wait_until(t - trajectory.t_s[0])
            stamp = self.cell.start_ns + round((t - trajectory.t_s[0]) * 1e9)
            yield JointSample(stamp, self.cell.reported(t))


class SimulatedCamera(CameraDriver):
    """The camera of a :class:`SimulatedCell`: renders frames at ``fps`` on the camera clock."""

    def __init__(self, cell: SimulatedCell) -> None:
        self.cell = cell
        self._stop = threading.Event()

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The simulated camera's intrinsics."""
        return self.cell.camera.intrinsics

    @property
    def depth_unit_m(self) -> float:
        """Metres per count of the simulated depth."""
        return self.cell.camera.model.depth_unit_m

    def start(self) -> None:
        """Nothing to connect."""
        self._stop.clear()

    def stop(self) -> None:
        """Stop rendering."""
        self._stop.set()

    @property
    def clock_info(self) -> ClockInfo:
        """The simulated camera clock (the robot clock minus the simulated time offset)."""
        return ClockInfo(timebase=SIMULATED, source="simulated camera clock")

    @property
    def live(self) -> bool:
        """The simulated camera's frames end with the trajectory."""
        return False

    def frames(self) -> Iterator[DepthFrame]:
        """Frames whose instants fall inside the trajectory, stamped on the camera clock."""
        trajectory = self.cell.trajectory()
        offset = self.cell.errors.time_offset_s
        for k in range(int(np.floor(trajectory.duration_s * self.cell.fps + 1e-9)) + 1):
            if self._stop.is_set():
                return
            elapsed = k / self.cell.fps
            self.cell.wait_until(elapsed)
            # The camera stamps with its own clock: robot time minus the offset.
            stamp = self.cell.start_ns + round((elapsed - offset) * 1e9)
            yield DepthFrame(stamp, self.cell.render(trajectory.t_s[0] + elapsed, stamp), k)


def make_cell(
    meshes: Sequence[Any],
    intrinsics: CameraIntrinsics,
    noise: DepthNoiseModel,
    flange_T_camera: np.ndarray,
    *,
    robot: RobotModel | None = None,
    errors: KinematicErrors | None = None,
    fps: float = 30.0,
    joint_rate_hz: float = 300.0,
    pace: Pace = "fast",
    seed: int = 0,
) -> tuple[SimulatedCell, SimulatedCamera, SimulatedRobot]:
    """Build a simulated cell and its two drivers."""
    cell = SimulatedCell(
        robot=robot or RobotModel.builtin(),
        camera=SimulatedDepthCamera(meshes, intrinsics, noise, seed=seed),
        flange_T_camera=flange_T_camera,
        errors=errors or KinematicErrors(),
        fps=fps,
        joint_rate_hz=joint_rate_hz,
        pace=pace,
    )
    return cell, SimulatedCamera(cell), SimulatedRobot(cell)
