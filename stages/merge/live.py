"""Streaming merge: frames and joint states from drivers, posed on the fly, merged as they come.

:class:`LivePoser` holds frames in a small queue until the joint states cover their stamp, then poses
them by linear interpolation of the joints (as ingest does), forward kinematics and the hand-eye.
:class:`MergeSink` plugs it and a :class:`~cellscan.stages.merge.cylinder.CylinderMerge` into
``run_capture``, so a live camera, the replay driver or the simulated cell feed the same merge.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from cellscan.recordings.drivers.base import DepthFrame, JointSample
from cellscan.recordings.drivers.capture import CaptureStats
from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.tf import TransformTree
from cellscan.recordings.formats.topics import TopicOverrides, choose_topics
from cellscan.recordings.models.robot import RobotModel
from cellscan.stages.merge.cylinder import CylinderMerge, VoxelCloud
from cellscan.stages.merge.errors import MergeError
from cellscan.stages.merge.source import PosedFrame

MAX_WAITING = 64  # frames waiting for joint states; beyond this the joint stream has stalled
HISTORY_NS = 2 * 10**9  # joint states kept behind the newest frame: the streams may lag each other


class LivePoser:
    """Poses stamped depth frames from a stream of joint states; never extrapolates."""

    def __init__(
        self,
        robot: RobotModel,
        joint_names: tuple[str, ...],
        flange_T_camera: np.ndarray,
        time_offset_s: float = 0.0,
    ) -> None:
        self.robot, self.flange_T_camera = robot, flange_T_camera
        self.order = robot.order_joints(joint_names, source="live joint states")
        self.offset_ns = round(time_offset_s * 1e9)
        self.joints: deque[tuple[int, np.ndarray]] = deque()
        self.waiting: deque[DepthFrame] = deque()
        self.counts = {"posed": 0, "before_joint_data": 0, "after_joint_data": 0}
        self.newest_frame = -(2**62)

    def joint(self, sample: JointSample) -> list[tuple[DepthFrame, np.ndarray]]:
        """Add a joint state; return the frames it lets us pose."""
        if self.joints and sample.stamp_ns <= self.joints[-1][0]:
            return []
        self.joints.append((sample.stamp_ns, np.asarray(sample.positions, float)[self.order]))
        return self._release()

    def frame(self, frame: DepthFrame) -> list[tuple[DepthFrame, np.ndarray]]:
        """Add a frame; return the frames that can be posed now."""
        if len(self.waiting) >= MAX_WAITING:
            raise MergeError(
                f"live merge: {MAX_WAITING} frames wait for joint states; the robot stream has stalled"
            )
        self.waiting.append(frame)
        self.newest_frame = max(self.newest_frame, frame.stamp_ns + self.offset_ns)
        return self._release()

    def finish(self) -> None:
        """Count the frames the joint data never reached."""
        self.counts["after_joint_data"] += len(self.waiting)
        self.waiting.clear()

    def _release(self) -> list[tuple[DepthFrame, np.ndarray]]:
        out = []
        while self.waiting and self.joints:
            frame = self.waiting[0]
            t = frame.stamp_ns + self.offset_ns
            if t < self.joints[0][0]:
                self.waiting.popleft()
                self.counts["before_joint_data"] += 1
                continue
            if t > self.joints[-1][0]:
                break
            out.append((self.waiting.popleft(), self._pose(t)))
        # Forget joint states no frame can need any more (bounded memory).
        oldest_needed = self.newest_frame - HISTORY_NS
        if self.waiting:
            oldest_needed = min(oldest_needed, self.waiting[0].stamp_ns + self.offset_ns)
        while len(self.joints) > 2 and self.joints[1][0] < oldest_needed:
            self.joints.popleft()
        return out

    def _pose(self, t: int) -> np.ndarray:
        stamps = np.array([s for s, _ in self.joints], dtype=np.int64)
        i = int(np.searchsorted(stamps, t, side="right")) - 1
        i = min(max(i, 0), len(stamps) - 2) if len(stamps) > 1 else 0
        if len(stamps) == 1:
            q = self.joints[0][1]
        else:
            (t0, q0), (t1, q1) = self.joints[i], self.joints[i + 1]
            q = q0 + (q1 - q0) * ((t - t0) / (t1 - t0))
        self.counts["posed"] += 1
        return np.asarray(self.robot.fk(q) @ self.flange_T_camera, dtype=np.float64)


class MergeSink:
    """A capture sink that poses frames live and merges them."""

    def __init__(self, merger: CylinderMerge, poser: LivePoser, depth_unit_m: float) -> None:
        self.merger, self.poser, self.unit = merger, poser, depth_unit_m
        self.index = 0
        self.batch: list[PosedFrame] = []  # posed frames for the merger's next add_many
        self.cloud: VoxelCloud | None = None

    def begin(self, stamp_ns: int) -> None:
        """Nothing to do before the first item."""

    def put(self, item: DepthFrame | JointSample) -> None:
        """Pose what can be posed and merge it."""
        ready = self.poser.frame(item) if isinstance(item, DepthFrame) else self.poser.joint(item)
        for frame, base_T_camera in ready:
            self.batch.append(PosedFrame(self.index, frame.stamp_ns, frame.depth, self.unit, base_T_camera))
            self.index += 1
        if len(self.batch) >= self.merger.batch:
            self.merger.add_many(self.batch)
            self.batch = []

    def end(self, stats: CaptureStats, last_stamp_ns: int) -> None:
        """Close the last round."""
        self.poser.finish()
        self.merger.add_many(self.batch)
        self.batch = []
        self.cloud = self.merger.finish()
        self.cloud.counts.update(self.poser.counts)
        self.cloud.counts["frames_dropped"] = stats.frames_dropped


def recording_statics(recording: Path, flange_frame: str = "tool0") -> tuple[RobotModel, np.ndarray | None]:
    """The robot model (/robot_description or the built-in) and the hand-eye (/tf_static) of a recording."""
    with open_recording(recording) as rec:
        topics = choose_topics(rec, TopicOverrides())
        tree, text, frame_id = TransformTree(), None, ""
        wanted = [t for t in (topics.tf_static, topics.robot_description, topics.camera_info) if t]
        for message in rec.messages(wanted):
            if message.topic == topics.tf_static:
                tree.add_message(message.msg)
            elif message.topic == topics.robot_description:
                text = str(message.msg.data)
            elif not frame_id:
                frame_id = str(message.msg.header.frame_id)
    robot = (
        RobotModel.from_urdf_string(text, source=f"{recording}: /robot_description")
        if text
        else RobotModel.builtin()
    )
    hand_eye = None
    if frame_id and frame_id in tree.frames and flange_frame in tree.frames:
        hand_eye = tree.lookup(flange_frame, frame_id)
    return robot, hand_eye


def follow(
    recording: Path,
    merger: CylinderMerge,
    *,
    pace: str = "recorded",
    flange_T_camera: np.ndarray | None = None,
    time_offset_s: float = 0.0,
) -> VoxelCloud:
    """Merge a recording while the replay drivers play it back (a live-like stream).

    Raises:
        MergeError: No hand-eye is known (none given, none in /tf_static).
    """
    from cellscan.recordings.drivers.capture import CaptureSettings, run_capture
    from cellscan.recordings.drivers.replay import ReplayCamera, ReplayClock, ReplayRobot
    from cellscan.recordings.models.trajectory import JointTrajectory

    robot_model, recorded_hand_eye = recording_statics(recording)
    hand_eye = flange_T_camera if flange_T_camera is not None else recorded_hand_eye
    if hand_eye is None:
        raise MergeError(f"{recording}: no flange_T_camera in /tf_static; give --flange-T-camera")
    clock = ReplayClock("fast" if pace == "fast" else "recorded")
    camera, robot = ReplayCamera(recording, clock), ReplayRobot(recording, clock)
    with camera, robot:
        poser = LivePoser(robot_model, robot.joint_names, hand_eye, time_offset_s)
        sink = MergeSink(merger, poser, camera.depth_unit_m)
        idle = JointTrajectory(
            robot_model.joint_names, np.array([0.0, 1.0]), np.zeros((2, len(robot_model.joint_names)))
        )
        run_capture(camera, robot, idle, [sink], CaptureSettings(drop_when_full=pace != "fast"))
    assert sink.cloud is not None
    return sink.cloud
