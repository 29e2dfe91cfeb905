"""Replay: an existing recording played back through the driver interfaces.

:class:`ReplayCamera` yields the recording's depth frames and :class:`ReplayRobot` its joint states,
at the recorded pace (sleeping between messages, against one shared clock) or as fast as possible.
This stands in for the camera and the robot when testing streaming consumers against a live-like
source.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cellscan.recordings.drivers.base import CameraDriver, DepthFrame, JointSample, RobotDriver
from cellscan.recordings.drivers.choices import ReplayPace
from cellscan.recordings.drivers.clocks import ClockInfo
from cellscan.recordings.formats.depth import decode_depth, default_depth_scale
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.stamps import stamp_ns
from cellscan.recordings.formats.topics import TopicOverrides, choose_topics
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.trajectory import JointTrajectory

RECORDED = "recording"
"""Timebase of replayed stamps: whatever the replayed recording's stamps count."""


@dataclass
class ReplayClock:
    """Maps recording time to wall time so that both replay drivers keep the recorded pace together."""

    pace: ReplayPace = "recorded"
    _origin: tuple[float, int] | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def wait(self, stamp_ns: int) -> None:
        """Sleep until the wall time of ``stamp_ns`` (the first stamp seen starts the clock)."""
        if self.pace == "fast":
            return
        with self._lock:
            if self._origin is None:
                self._origin = (time.monotonic(), stamp_ns)
            wall0, stamp0 = self._origin
        delay = wall0 + (stamp_ns - stamp0) / 1e9 - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class ReplayCamera(CameraDriver):
    """Depth frames of a recording, in recorded order and pace."""

    def __init__(
        self, recording: Path, clock: ReplayClock | None = None, topics: TopicOverrides | None = None
    ) -> None:
        self.recording, self.clock = recording, clock or ReplayClock()
        self._topics = topics or TopicOverrides()
        self._intrinsics: CameraIntrinsics | None = None
        self._stop = threading.Event()
        self._unit = 0.001

    def start(self) -> None:
        """Read the intrinsics (the first camera_info) of the recording."""
        self._stop.clear()
        with open_recording(self.recording) as rec:
            topics = choose_topics(rec, self._topics)
            self._depth_topic = topics.depth
            for message in rec.messages([topics.camera_info]):
                self._intrinsics = CameraIntrinsics.from_camera_info(
                    message.msg, f"{rec.path}: {topics.camera_info}"
                )
                break
        if self._intrinsics is None:
            raise RecordingContentError(f"{self.recording}: no camera_info message to replay")

    def stop(self) -> None:
        """Stop replaying."""
        self._stop.set()

    @property
    def clock_info(self) -> ClockInfo:
        """The recording's own stamps."""
        return ClockInfo(timebase=RECORDED, source=f"depth stamps of {self.recording}")

    @property
    def live(self) -> bool:
        """A replay ends with the recording."""
        return False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the recording (after start)."""
        if self._intrinsics is None:
            raise RecordingContentError(f"{self.recording}: replay camera not started")
        return self._intrinsics

    @property
    def depth_unit_m(self) -> float:
        """Metres per count (realsense-ros convention for uint16)."""
        return self._unit

    def frames(self) -> Iterator[DepthFrame]:
        """The recording's depth frames (uint16; float depth is converted to counts of 1 mm)."""
        with open_recording(self.recording) as rec:
            msgtype = rec.topics[self._depth_topic].msgtype
            for sequence, message in enumerate(rec.messages([self._depth_topic])):
                if self._stop.is_set():
                    return
                depth, _ = decode_depth(message.msg, msgtype, f"{rec.path}: {self._depth_topic}")
                stamp = stamp_ns(message.msg, message.log_time_ns)
                self.clock.wait(message.log_time_ns)
                if depth.dtype != np.uint16:
                    depth = np.rint(np.nan_to_num(depth) / default_depth_scale("16UC1")).astype(np.uint16)
                yield DepthFrame(stamp, depth, sequence)


class ReplayRobot(RobotDriver):
    """Joint states of a recording; ``execute`` starts the playback (the recorded motion is what it is)."""

    def __init__(
        self, recording: Path, clock: ReplayClock | None = None, joint_topic: str | None = None
    ) -> None:
        self.recording, self.clock = recording, clock or ReplayClock()
        self._joint_topic = joint_topic
        self._names: tuple[str, ...] = ()
        self._stop = threading.Event()
        self._go = threading.Event()

    def start(self) -> None:
        """Find the joint-state topic and its joint names."""
        self._stop.clear()
        with open_recording(self.recording) as rec:
            topic = choose_topics(rec, TopicOverrides(joint_states=self._joint_topic)).joint_states
            if topic is None:
                raise RecordingContentError(f"{self.recording}: no JointState topic to replay")
            self._joint_topic = topic
            for message in rec.messages([topic]):
                self._names = tuple(str(n) for n in message.msg.name)
                break

    def stop(self) -> None:
        """Stop replaying."""
        self._stop.set()
        self._go.set()

    @property
    def clock_info(self) -> ClockInfo:
        """The recording's own stamps."""
        return ClockInfo(timebase=RECORDED, source=f"joint-state stamps of {self.recording}")

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names of the recording."""
        return self._names

    def execute(self, trajectory: JointTrajectory) -> None:
        """Start playback; the recording, not ``trajectory``, decides the motion."""
        self._go.set()

    def joint_states(self) -> Iterator[JointSample]:
        """The recording's joint states."""
        self._go.wait()
        assert self._joint_topic is not None
        with open_recording(self.recording) as rec:
            for message in rec.messages([self._joint_topic]):
                if self._stop.is_set():
                    return
                self.clock.wait(message.log_time_ns)
                yield JointSample(
                    stamp_ns(message.msg, message.log_time_ns), np.asarray(message.msg.position, float)
                )
