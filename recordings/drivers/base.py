"""The driver interfaces capture talks to: a depth camera and a robot arm.

A camera yields stamped depth frames; a robot executes a joint trajectory and yields stamped joint
states while it moves. Both are context managers (``start`` on enter, ``stop`` on exit). Stamps are
nanoseconds on the device's clock; the offset between the two clocks is the robot-camera time offset
that ingest corrects; :attr:`Driver.clock_info` says which clock that is, so that a capture can refuse
a camera and a robot whose stamps cannot be related.

``stop`` may be called from another thread while ``frames`` or ``joint_states`` is being iterated: the
iterator then ends. That is how a capture ends a camera that streams until it is stopped.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from cellscan.recordings.drivers.clocks import ClockInfo
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.trajectory import JointTrajectory


@dataclass(frozen=True)
class DepthFrame:
    """One depth frame from a camera driver.

    Attributes:
        stamp_ns: Capture time on the camera clock, ns.
        depth: (height, width) uint16 depth counts (metres = counts x ``depth_unit_m``); 0 = no data.
        sequence: The device's frame counter; a gap means the device dropped frames.
    """

    stamp_ns: int
    depth: np.ndarray
    sequence: int


@dataclass(frozen=True)
class JointSample:
    """One joint state from a robot driver.

    Attributes:
        stamp_ns: Time on the robot clock, ns.
        positions: Joint positions (rad) in the driver's ``joint_names`` order.
    """

    stamp_ns: int
    positions: np.ndarray


class Driver(ABC):
    """Start/stop lifecycle shared by every driver."""

    @abstractmethod
    def start(self) -> None:
        """Connect and start streaming."""

    @abstractmethod
    def stop(self) -> None:
        """Stop streaming and release the device (safe to call twice, and from another thread)."""

    @property
    @abstractmethod
    def clock_info(self) -> ClockInfo:
        """What the stamps count, valid after ``start``."""

    def __enter__(self) -> Driver:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


class CameraDriver(Driver):
    """A depth camera."""

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics:
        """Depth intrinsics (ROS conventions), valid after ``start``."""

    @property
    @abstractmethod
    def depth_unit_m(self) -> float:
        """Metres per depth count."""

    @property
    def live(self) -> bool:
        """True when the camera streams until :meth:`stop` (a real device), False when its frames end.

        A capture stops a live camera when the robot's trajectory ends, and waits for the end of a
        finite one (a simulation or a replay).
        """
        return True

    @abstractmethod
    def frames(self) -> Iterator[DepthFrame]:
        """Yield frames as they arrive; the iterator ends when the driver stops or the source ends."""


class RobotDriver(Driver):
    """A robot arm."""

    @property
    @abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """Joint names, the order of every :class:`JointSample`."""

    @abstractmethod
    def execute(self, trajectory: JointTrajectory) -> None:
        """Start executing a trajectory (returns at once; ``joint_states`` follows the motion)."""

    @abstractmethod
    def joint_states(self) -> Iterator[JointSample]:
        """Yield joint states until the trajectory has been executed (or the driver stops)."""
