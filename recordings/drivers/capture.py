"""Capture: run a camera driver and a robot driver together and record everything as it arrives.

Two producer threads (camera frames, joint states) feed one queue that the writer drains into a
:class:`~cellscan.recordings.formats.writer.RecordingWriter`. Frames and joint states hold separate slots
(``queue_size`` frames, ``JOINT_SLOTS`` joint states), so memory is bounded and a burst of joint
states can never crowd out frames. In real time, a camera frame that finds no free frame slot is
dropped and counted (the camera would not wait either); joint states are small and always wait.
In simulated "fast" time nothing is dropped: the producers wait for the writer instead. The counts
go into the recording (``/cellscan/capture``, a JSON ``std_msgs/String`` written last) and on screen.

The robot's trajectory decides how long a capture lasts: when its joint states end, a live camera
(one that streams until stopped) is stopped, the frames already queued are written, and the capture
returns; a finite camera (simulation, replay) is read to its end. Before anything moves, the two
drivers' clocks are checked to count the same timebase
(:func:`~cellscan.recordings.drivers.clocks.check_clocks`), and both clocks are written to the
recording on ``/cellscan/clocks``.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from cellscan.recordings.drivers.base import CameraDriver, DepthFrame, JointSample, RobotDriver
from cellscan.recordings.drivers.clocks import ClockCheck, check_clocks
from cellscan.recordings.drivers.errors import DriverError
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.formats.writer import RecordingWriter
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory

DEPTH_TOPIC = "/camera/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/camera/depth/camera_info"
STATS_TOPIC = "/cellscan/capture"
CLOCKS_TOPIC = "/cellscan/clocks"
"""Both drivers' clocks as JSON (``ClockCheck.to_json``): what the stamps count, lags, offsets."""
CAMERA_LINK = "camera_link"
JOINT_SLOTS = 4096
CAMERA_STOP_TIMEOUT_S = 5.0
"""How long a live camera may take to end its frames after the capture stops it."""


@dataclass(frozen=True)
class _Done:
    """End marker a producer thread posts, naming itself."""

    producer: str


@dataclass
class CaptureStats:
    """What a capture did.

    Attributes:
        frames_received: Frames the camera driver delivered.
        frames_written: Frames written to the recording.
        frames_dropped: Frames dropped because the writer fell behind (queue full).
        device_gaps: Frames the device itself skipped (gaps in its frame counter).
        joint_samples: Joint states written.
        seconds: Wall-clock duration.
        max_queue: Most frames ever waiting for the writer.
    """

    frames_received: int = 0
    frames_written: int = 0
    frames_dropped: int = 0
    device_gaps: int = 0
    joint_samples: int = 0
    seconds: float = 0.0
    max_queue: int = 0


@dataclass(frozen=True)
class CaptureSettings:
    """How to capture.

    Attributes:
        queue_size: Bound of the frame queue (frames).
        drop_when_full: Drop camera frames when the queue is full (real time) instead of waiting.
        flange_T_camera: Hand-eye written to /tf_static (tool0 -> camera optical frame); None: omitted.
        flange_frame: Robot flange frame name.
    """

    queue_size: int = 64
    drop_when_full: bool = True
    flange_T_camera: np.ndarray | None = None
    flange_frame: str = "tool0"


@dataclass
class _Shared:
    """State shared by the capture threads."""

    items: queue.Queue[Any]
    frame_slots: threading.Semaphore
    joint_slots: threading.Semaphore = field(default_factory=lambda: threading.Semaphore(JOINT_SLOTS))
    stats: CaptureStats = field(default_factory=CaptureStats)
    errors: list[BaseException] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    frames_queued: int = 0


def _camera_loop(
    camera: CameraDriver, shared: _Shared, settings: CaptureSettings, stop: threading.Event
) -> None:
    last_sequence: int | None = None
    for frame in camera.frames():
        if stop.is_set():
            break
        with shared.lock:
            shared.stats.frames_received += 1
            if last_sequence is not None and frame.sequence > last_sequence + 1:
                shared.stats.device_gaps += frame.sequence - last_sequence - 1
        last_sequence = frame.sequence
        if shared.frame_slots.acquire(blocking=not settings.drop_when_full):
            with shared.lock:
                shared.frames_queued += 1
                shared.stats.max_queue = max(shared.stats.max_queue, shared.frames_queued)
            shared.items.put(frame)
        else:
            with shared.lock:
                shared.stats.frames_dropped += 1


def _robot_loop(robot: RobotDriver, shared: _Shared) -> None:
    for sample in robot.joint_states():
        shared.joint_slots.acquire()
        shared.items.put(sample)


def _guard(target: Callable[..., None], shared: _Shared, name: str, *args: Any) -> Callable[[], None]:
    """Run a thread body, keep its exception for the main thread, and always signal completion."""

    def run() -> None:
        try:
            target(*args)
        except BaseException as exc:  # re-raised in the main thread
            shared.errors.append(exc)
        finally:
            shared.items.put(_Done(name))

    return run


class CaptureSink(Protocol):
    """Where captured items go: a recording, a live merge, or both."""

    def begin(self, stamp_ns: int) -> None:
        """Called before the first item, with its stamp."""

    def put(self, item: DepthFrame | JointSample) -> None:
        """Take one frame or joint state."""

    def end(self, stats: CaptureStats, last_stamp_ns: int) -> None:
        """Called once after the last item."""


class RecordingSink:
    """Writes captured items as ROS messages, the static topics first and the counts last."""

    def __init__(
        self,
        writer: RecordingWriter,
        camera: CameraDriver,
        robot: RobotDriver,
        robot_model: RobotModel,
        settings: CaptureSettings,
    ) -> None:
        self.writer, self.camera, self.robot = writer, camera, robot
        self.joint_names = robot.joint_names
        self.robot_model, self.settings = robot_model, settings

    def begin(self, stamp_ns: int) -> None:
        """Write /robot_description and the hand-eye in /tf_static."""
        write_static(self.writer, self.robot_model, self.camera, self.settings, stamp_ns)

    def put(self, item: DepthFrame | JointSample) -> None:
        """Write a depth frame with its camera_info, or a joint state."""
        if isinstance(item, DepthFrame):
            intr = self.camera.intrinsics
            k = np.array([[intr.fx, 0.0, intr.cx], [0.0, intr.fy, intr.cy], [0.0, 0.0, 1.0]])
            self.writer.write_camera_info(
                INFO_TOPIC,
                item.stamp_ns,
                width=intr.width,
                height=intr.height,
                K=k,
                D=intr.distortion,
                distortion_model=intr.distortion_model,
                frame_id=intr.frame_id,
            )
            self.writer.write_depth(DEPTH_TOPIC, item.stamp_ns, item.depth, frame_id=intr.frame_id)
        else:
            self.writer.write_joint_state(
                "/joint_states", item.stamp_ns, self.joint_names, item.positions.tolist()
            )

    def end(self, stats: CaptureStats, last_stamp_ns: int) -> None:
        """Write both clocks (as they are at the end) on /cellscan/clocks, the counts on /cellscan/capture."""
        clocks = ClockCheck(self.camera.clock_info, self.robot.clock_info)
        self.writer.write_string(CLOCKS_TOPIC, last_stamp_ns, json.dumps(clocks.to_json(), sort_keys=True))
        self.writer.write_string(STATS_TOPIC, last_stamp_ns, json.dumps(asdict(stats), sort_keys=True))


def write_static(
    writer: RecordingWriter,
    robot_model: RobotModel,
    camera: CameraDriver,
    settings: CaptureSettings,
    stamp_ns: int,
) -> None:
    """Write /robot_description and the hand-eye in /tf_static."""
    writer.write_string("/robot_description", stamp_ns, robot_model.urdf_text)
    if settings.flange_T_camera is not None:
        chain = [(settings.flange_frame, camera.intrinsics.frame_id, settings.flange_T_camera)]
        writer.write_tf(stamp_ns, chain, static=True)


def capture(
    camera: CameraDriver,
    robot: RobotDriver,
    trajectory: JointTrajectory,
    writer: RecordingWriter,
    robot_model: RobotModel,
    settings: CaptureSettings = CaptureSettings(),
    on_frame: Callable[[CaptureStats], None] | None = None,
    extra_sinks: Sequence[CaptureSink] = (),
) -> CaptureStats:
    """Execute ``trajectory`` while recording the camera and the joint states.

    Args:
        camera: A started camera driver.
        robot: A started robot driver.
        trajectory: What the robot executes.
        writer: The open recording.
        robot_model: Written as /robot_description.
        settings: Queue and hand-eye settings.
        on_frame: Called from the writer loop after each written frame (progress).
        extra_sinks: Also given every item (e.g. a live merge).

    Returns:
        The counts, also written to the recording on ``/cellscan/capture``.

    Raises:
        DriverError: The two drivers' clocks cannot be related, or a driver failed.
        RecordingContentError: No depth frame was written.
    """
    sink = RecordingSink(writer, camera, robot, robot_model, settings)
    stats = run_capture(camera, robot, trajectory, [sink, *extra_sinks], settings, on_frame)
    if stats.frames_written == 0:
        raise RecordingContentError(
            f"{writer.path}: capture wrote no depth frame ({stats.frames_received} received, "
            f"{stats.frames_dropped} dropped); the recording holds no scan"
        )
    return stats


def run_capture(
    camera: CameraDriver,
    robot: RobotDriver,
    trajectory: JointTrajectory,
    sinks: Sequence[CaptureSink],
    settings: CaptureSettings = CaptureSettings(),
    on_frame: Callable[[CaptureStats], None] | None = None,
) -> CaptureStats:
    """Execute ``trajectory`` while the camera and robot drivers stream into ``sinks``.

    Raises:
        DriverError: The clocks cannot be related, a driver failed, or a live camera did not stop.
    """
    check_clocks(camera.clock_info, robot.clock_info)
    shared = _Shared(items=queue.Queue(), frame_slots=threading.Semaphore(settings.queue_size))
    stop = threading.Event()
    t0 = time.perf_counter()
    robot.execute(trajectory)
    threads = [
        threading.Thread(
            target=_guard(_camera_loop, shared, "camera", camera, shared, settings, stop),
            name="camera",
            daemon=True,
        ),
        threading.Thread(
            target=_guard(_robot_loop, shared, "robot", robot, shared), name="robot", daemon=True
        ),
    ]
    for thread in threads:
        thread.start()

    def stop_camera() -> None:
        stop.set()
        camera.stop()

    try:
        last_stamp = _drain(shared, sinks, on_frame, stop_camera if camera.live else None)
    finally:
        stop.set()
        camera.stop()
        robot.stop()
        _drain_rest(shared, threads)
    if shared.errors:
        raise shared.errors[0]
    shared.stats.seconds = round(time.perf_counter() - t0, 3)
    for sink in sinks:
        sink.end(shared.stats, last_stamp)
    return shared.stats


def _drain(
    shared: _Shared,
    sinks: Sequence[CaptureSink],
    on_frame: Callable[[CaptureStats], None] | None,
    stop_camera: Callable[[], None] | None,
) -> int:
    """Hand queue items to the sinks until both producers are done; return the last stamp.

    ``stop_camera`` (for a live camera) is called when the robot is done; the camera must then end
    within ``CAMERA_STOP_TIMEOUT_S``.
    """
    done: set[str] = set()
    last = -1
    deadline: float | None = None
    while len(done) < 2:
        try:
            timeout = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            item = shared.items.get(timeout=timeout)
        except queue.Empty:
            raise DriverError(
                f"capture: the camera kept streaming {CAMERA_STOP_TIMEOUT_S} s after it was stopped at the "
                "end of the trajectory; its driver's stop() must end frames()"
            ) from None
        if isinstance(item, _Done):
            done.add(item.producer)
            if shared.errors:
                break
            if item.producer == "robot" and "camera" not in done and stop_camera is not None:
                stop_camera()
                deadline = time.monotonic() + CAMERA_STOP_TIMEOUT_S
            continue
        if last < 0:
            for sink in sinks:
                sink.begin(item.stamp_ns)
        for sink in sinks:
            sink.put(item)
        last = max(last, item.stamp_ns)
        if isinstance(item, DepthFrame):
            with shared.lock:
                shared.frames_queued -= 1
            shared.frame_slots.release()
            shared.stats.frames_written += 1
            if on_frame is not None:
                on_frame(shared.stats)
        else:
            shared.joint_slots.release()
            shared.stats.joint_samples += 1
    return max(last, 0)


def _drain_rest(shared: _Shared, threads: list[threading.Thread]) -> None:
    """Unblock and join producers after an error or the end (they may wait for a free slot).

    A producer still blocked in its driver ``CAMERA_STOP_TIMEOUT_S`` after the drivers were stopped is
    left behind (the threads are daemons), so that a hung device cannot hang the capture.
    """
    deadline = time.monotonic() + CAMERA_STOP_TIMEOUT_S
    while any(t.is_alive() for t in threads) and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            item = shared.items.get(timeout=0.05)
            slots = shared.frame_slots if isinstance(item, DepthFrame) else shared.joint_slots
            if not isinstance(item, _Done):
                slots.release()
    for thread in threads:
        thread.join(timeout=max(deadline - time.monotonic(), 0.0))
