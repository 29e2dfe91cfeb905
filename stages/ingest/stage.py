"""The ingest stage: a recording in, the frames, camera, joints and poses artefacts out.

Two passes over the recording keep memory bounded: the first reads the small topics (camera_info,
joint states, /tf_static, /robot_description, realsense options), the second streams the depth frames
straight into ``frames.parquet``. Poses are then computed for the kept frames' stamps.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cellscan.recordings.drivers.capture import CLOCKS_TOPIC
from cellscan.recordings.errors import RecordingError
from cellscan.recordings.formats.depth import decode_depth, default_depth_scale
from cellscan.recordings.formats.reader import Recording, open_recording
from cellscan.recordings.formats.stamps import stamp_ns
from cellscan.recordings.formats.tf import TransformBuffer, TransformTree
from cellscan.recordings.formats.topics import TopicChoice, TopicOverrides, choose_topics
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.robot import RobotModel
from cellscan.stages.ingest.errors import IngestError
from cellscan.stages.ingest.frames import FrameWriter
from cellscan.stages.ingest.joints import JointSamples, interpolate
from cellscan.stages.ingest.tfposes import tf_poses

Progress = Callable[[int, int], None]
"""Called with (frames done, frames in the recording) as frames stream."""

MATRIX = pa.list_(pa.float64(), 16)

PoseSource = Literal["auto", "joints", "tf"]


@dataclass(frozen=True)
class IngestSettings:
    """Parameters of ingest (everything but the recording itself).

    Attributes:
        topics: Topic names that override discovery.
        depth_scale: Metres per depth unit; None takes the recording's (or the encoding's default).
        time_offset_s: Added to camera stamps to get robot-clock stamps.
        urdf: Robot URDF file; None takes ``/robot_description`` or the built-in IRB 2600.
        base_frame: Robot base frame name.
        flange_frame: Robot flange frame name.
        flange_T_camera: Hand-eye transform (row-major 16 floats) to the depth optical frame; None takes
            the recording's /tf_static chain.
        poses: Where poses come from: ``joints`` (forward kinematics of the joint states), ``tf`` (the
            recorded /tf and /tf_static chain from the base frame to the camera frame), or ``auto``
            (joints, or /tf when the recording has no joint states).
        camera_frame: The chain's camera end for /tf poses; None takes camera_info's ``frame_id``.
    """

    topics: TopicOverrides = field(default_factory=TopicOverrides)
    depth_scale: float | None = None
    time_offset_s: float = 0.0
    urdf: Path | None = None
    base_frame: str = "base_link"
    flange_frame: str = "tool0"
    flange_T_camera: tuple[float, ...] | None = None
    poses: PoseSource = "auto"
    camera_frame: str | None = None

    def to_params(self) -> dict[str, Any]:
        """JSON-ready parameters for the manifest (the pose options only when not their defaults)."""
        params = asdict(self)
        params["urdf"] = str(self.urdf) if self.urdf else None
        params["flange_T_camera"] = list(self.flange_T_camera) if self.flange_T_camera else None
        # Left out at their defaults so that existing workspaces' parameters, and their caching, hold.
        if self.poses == "auto":
            del params["poses"]
        if self.camera_frame is None:
            del params["camera_frame"]
        return params


@dataclass
class IngestSummary:
    """What ingest did: counts for the manifest and things the user should know."""

    counts: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class _Metadata:
    """Everything read in the first pass."""

    camera: CameraIntrinsics | None = None
    camera_messages: int = 0
    joints: JointSamples = field(default_factory=JointSamples)
    tf: TransformTree = field(default_factory=TransformTree)
    tf_buffer: TransformBuffer = field(default_factory=TransformBuffer)
    robot_description: str | None = None
    depth_units: float | None = None


def ingest(
    recording: Path, settings: IngestSettings, out_dir: Path, progress: Progress | None = None
) -> IngestSummary:
    """Turn a recording into ingest artefacts in ``out_dir``.

    Args:
        recording: A ROS 1 bag, a ROS 2 bag folder, an MCAP file or a realsense-viewer bag.
        settings: Ingest parameters.
        out_dir: Existing, empty folder for the outputs (the runner renames it into place).
        progress: Optional callback as frames stream.

    Returns:
        Counts, warnings and notes.

    Raises:
        IngestError: The recording does not give what ingest needs.
        RecordingError: The recording cannot be read.
    """
    summary = IngestSummary()
    with open_recording(recording) as rec:
        # The recovery line goes to the warnings instead: the user must know the recording was cut.
        summary.notes.extend(n for n in rec.notes if rec.recovery is None or n != rec.recovery.describe())
        topics = choose_topics(rec, settings.topics)
        meta = _read_metadata(rec, topics)
        camera = _require_camera(rec, topics, meta)
        with FrameWriter(out_dir / "frames.parquet") as frames:
            total = _stream_frames(rec, topics, camera, frames, progress)
        if not frames.stamps:
            raise IngestError(
                f"{rec.path}: none of the {total} messages on {topics.depth} is a usable depth frame "
                f"(skipped: {frames.skipped or 'none'})"
            )
        scale, scale_source = _depth_scale(settings, meta, rec, topics, frames.encodings)
        robot = _robot_model(settings, meta, rec)
        _write_camera(out_dir / "camera.parquet", camera, topics, scale, scale_source)
        tf_counts: dict[str, Any] = {}
        if _poses_from_tf(settings, topics, meta, rec):
            has_joints = topics.joint_states is not None and bool(meta.joints.stamps)
            stamps, positions = (
                _joint_table(rec, topics, meta, robot, summary)
                if has_joints
                else (np.zeros(0, dtype=np.int64), np.zeros((0, len(robot.joint_names))))
            )
            poses, tf_counts, hand_eye_source = _write_tf_poses(
                out_dir / "poses.parquet", rec, frames.stamps, settings, meta, camera, summary
            )
            outside = 0  # the frames the /tf chain misses are counted in tf_counts
        else:
            hand_eye, hand_eye_source = _hand_eye(settings, meta, camera, summary)
            stamps, positions = _joint_table(rec, topics, meta, robot, summary)
            poses, outside = _write_poses(
                out_dir / "poses.parquet", frames.stamps, settings, robot, stamps, positions, hand_eye
            )
        _write_joints(
            out_dir / "joints.parquet", robot, stamps, positions, _model_label(settings, meta, robot)
        )
        if outside and len(stamps):
            summary.warnings.append(
                f"{outside} of {len(frames.stamps)} frames lie outside the joint data's time span "
                "and have no pose (not extrapolated)"
            )
        summary.counts = {
            "format": rec.format,
            "topics": {k: v for k, v in asdict(topics).items() if v is not None},
            "depth_messages": total,
            "frames": len(frames.stamps),
            "frames_skipped": frames.skipped,
            "width": camera.width,
            "height": camera.height,
            "depth_scale": scale,
            "depth_scale_source": scale_source,
            "joint_samples": len(stamps),
            "joint_samples_skipped": meta.joints.skipped,
            "poses": poses,
            "frames_outside_joint_data": outside,
            "robot_model": _model_label(settings, meta, robot),
            "hand_eye_source": hand_eye_source,
            **tf_counts,
        }
        if rec.recovery is not None:
            summary.counts["recovered"] = rec.recovery.to_json()
            summary.warnings.append(
                f"{rec.path}: {rec.recovery.describe()}; ingested {len(frames.stamps)} frames from it"
            )
    for reason, n in frames.skipped.items():
        summary.warnings.append(f"skipped {n} depth frame(s): {reason.replace('_', ' ')}")
    return summary


def _read_metadata(rec: Recording, topics: TopicChoice) -> _Metadata:
    meta = _Metadata()
    names = topics.metadata_topics() + ([CLOCKS_TOPIC] if CLOCKS_TOPIC in rec.topics else [])
    for message in rec.messages(names):
        where = f"{rec.path}: {message.topic}"
        if message.topic == CLOCKS_TOPIC:
            _check_clocks(str(message.msg.data), where)
        elif message.topic == topics.camera_info:
            _add_camera_info(meta, message.msg, where)
        elif message.topic == topics.joint_states:
            meta.joints.add(message.msg, message.log_time_ns, where)
        elif message.topic == topics.tf_static:
            meta.tf.add_message(message.msg)
            meta.tf_buffer.add_message(message.msg, static=True, where=where)
        elif message.topic == topics.tf:
            meta.tf_buffer.add_message(message.msg, static=False, where=where)
        elif message.topic == topics.robot_description:
            meta.robot_description = str(message.msg.data)
        elif message.topic == topics.depth_units:
            meta.depth_units = float(message.msg.data)
    return meta


def _check_clocks(text: str, where: str) -> None:
    """Refuse a capture whose camera and joint-state stamps count different clocks."""
    try:
        clocks = json.loads(text)
        camera, robot = clocks["camera"]["timebase"], clocks["robot"]["timebase"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise IngestError(
            f"{where}: not the capture's clock record (JSON with camera.timebase and robot.timebase)"
        ) from exc
    if camera != robot:
        raise IngestError(
            f"{where}: camera stamps count {camera} but joint states count {robot}; the clocks cannot be "
            "related, so no frame can be posed (re-capture with both on one clock)"
        )


def _add_camera_info(meta: _Metadata, msg: Any, where: str) -> None:
    camera = CameraIntrinsics.from_camera_info(msg, where)
    meta.camera_messages += 1
    if meta.camera is None:
        meta.camera = camera
    elif (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, camera.distortion) != (
        meta.camera.width,
        meta.camera.height,
        meta.camera.fx,
        meta.camera.fy,
        meta.camera.cx,
        meta.camera.cy,
        meta.camera.distortion,
    ):
        raise IngestError(
            f"{where}: camera_info message {meta.camera_messages} differs from the first; "
            "expected fixed intrinsics for the whole recording"
        )


def _require_camera(rec: Recording, topics: TopicChoice, meta: _Metadata) -> CameraIntrinsics:
    if meta.camera is None:
        raise IngestError(f"{rec.path}: topic {topics.camera_info} holds no camera_info message")
    return meta.camera


def _depth_scale(
    settings: IngestSettings, meta: _Metadata, rec: Recording, topics: TopicChoice, encodings: set[str]
) -> tuple[float, str]:
    if settings.depth_scale is not None:
        return settings.depth_scale, "settings"
    if meta.depth_units is not None:
        if not meta.depth_units > 0:
            raise IngestError(f"{rec.path}: {topics.depth_units} is {meta.depth_units}; expected > 0")
        return meta.depth_units, str(topics.depth_units)
    encoding = min(encodings)
    return default_depth_scale(encoding), f"default for {encoding}"


def _stream_frames(
    rec: Recording,
    topics: TopicChoice,
    camera: CameraIntrinsics,
    frames: FrameWriter,
    progress: Progress | None,
) -> int:
    info = rec.topics[topics.depth]
    total = info.count or 0
    seen = 0
    for message in rec.messages([topics.depth]):
        where = f"{rec.path}: {topics.depth} message {seen}"
        depth, encoding = decode_depth(message.msg, info.msgtype, where)
        if depth.shape != (camera.height, camera.width):
            raise IngestError(
                f"{where}: frame is {depth.shape[1]}x{depth.shape[0]} but {topics.camera_info} says "
                f"{camera.width}x{camera.height}"
            )
        frames.add(
            seen, stamp_ns(message.msg, message.log_time_ns), message.log_time_ns, depth, encoding, where
        )
        seen += 1
        if progress is not None:
            progress(seen, max(total, seen))
    if seen == 0:
        raise IngestError(f"{rec.path}: no depth frames on {topics.depth}; the recording is empty")
    return seen


def _robot_model(settings: IngestSettings, meta: _Metadata, rec: Recording) -> RobotModel:
    frames = {"base_frame": settings.base_frame, "flange_frame": settings.flange_frame}
    if settings.urdf is not None:
        return RobotModel.from_urdf_file(settings.urdf, **frames)
    if meta.robot_description:
        return RobotModel.from_urdf_string(
            meta.robot_description, source=f"{rec.path}: /robot_description", **frames
        )
    return RobotModel.builtin()


def _hand_eye(
    settings: IngestSettings, meta: _Metadata, camera: CameraIntrinsics, summary: IngestSummary
) -> tuple[np.ndarray | None, str]:
    if settings.flange_T_camera is not None:
        return np.asarray(settings.flange_T_camera, dtype=np.float64).reshape(4, 4), "settings"
    frame = camera.frame_id
    if frame and frame in meta.tf.frames and settings.flange_frame in meta.tf.frames:
        try:
            return meta.tf.lookup(
                settings.flange_frame, frame
            ), f"/tf_static {settings.flange_frame} -> {frame}"
        except RecordingError as exc:
            summary.warnings.append(str(exc))
    summary.warnings.append(
        f"no flange_T_camera: none given and /tf_static has no chain {settings.flange_frame} -> "
        f"{frame or '(camera_info has no frame_id)'}; poses.parquet holds base_T_flange only (calibrate, "
        "or give --flange-T-camera)"
    )
    return None, "none"


JOINT_SKIPS = {
    "non_finite": "skipped {n} joint sample(s) with non-finite positions",
    "reordered": "{n} joint sample(s) were logged out of stamp order; sorted by stamp",
    "duplicate_stamp": "skipped {n} joint sample(s) repeating an earlier stamp",
}
"""The warning for each kind of joint-sample skip counted in ``joint_samples_skipped``."""


def _joint_table(
    rec: Recording, topics: TopicChoice, meta: _Metadata, robot: RobotModel, summary: IngestSummary
) -> tuple[np.ndarray, np.ndarray]:
    if topics.joint_states is None or not meta.joints.stamps:
        dropped = meta.joints.skipped.get("non_finite", 0)
        what = (
            f"all {dropped} joint samples on {topics.joint_states} have non-finite positions"
            if dropped
            else "no joint states (sensor_msgs/JointState)"
        )
        summary.warnings.append(
            f"{rec.path}: {what}; poses.parquet has no rows, so later stages cannot place these frames"
        )
        return np.zeros(0, dtype=np.int64), np.zeros((0, len(robot.joint_names)))
    table = meta.joints.table(robot, f"{rec.path}: {topics.joint_states}")
    for reason, n in meta.joints.skipped.items():
        summary.warnings.append(f"{topics.joint_states}: {JOINT_SKIPS[reason].format(n=n)}")
    return table


def _write_table(path: Path, table: pa.Table, metadata: dict[str, str] | None = None) -> None:
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    pq.write_table(table, path, compression="zstd")


def _write_camera(
    path: Path, camera: CameraIntrinsics, topics: TopicChoice, scale: float, scale_source: str
) -> None:
    model, params = camera.colmap_model()
    row = {
        **asdict(camera),
        "distortion": list(camera.distortion),
        "colmap_model": model,
        "colmap_params": params,
        "depth_scale": scale,
        "depth_scale_source": scale_source,
        "depth_topic": topics.depth,
        "camera_info_topic": topics.camera_info,
    }
    _write_table(path, pa.Table.from_pylist([row]))


def _model_label(settings: IngestSettings, meta: _Metadata, robot: RobotModel) -> str:
    """Where the robot model came from, without the recording's path (artefacts must not depend on it)."""
    if settings.urdf is None and meta.robot_description:
        return "/robot_description of the recording"
    return robot.source


def _write_joints(
    path: Path, robot: RobotModel, stamps: np.ndarray, positions: np.ndarray, label: str
) -> None:
    columns = {"stamp_ns": pa.array(stamps, pa.int64())}
    for j, name in enumerate(robot.joint_names):
        columns[name] = pa.array(positions[:, j], pa.float64())
    _write_table(path, pa.table(columns), {"robot_model": label})


def _write_poses(
    path: Path,
    frame_stamps: list[int],
    settings: IngestSettings,
    robot: RobotModel,
    stamps: np.ndarray,
    positions: np.ndarray,
    hand_eye: np.ndarray | None,
) -> tuple[int, int]:
    camera_stamps = np.asarray(frame_stamps, dtype=np.int64)
    robot_stamps = camera_stamps + round(settings.time_offset_s * 1e9)
    inside, q = interpolate(stamps, positions, robot_stamps)
    base_T_flange = robot.fk(q) if len(q) else np.zeros((0, 4, 4))
    base_T_camera = base_T_flange @ hand_eye if hand_eye is not None else None
    _write_pose_table(path, camera_stamps, robot_stamps, inside, base_T_flange, base_T_camera, hand_eye)
    return len(q), int(np.count_nonzero(~inside))


def _write_pose_table(
    path: Path,
    camera_stamps: np.ndarray,
    robot_stamps: np.ndarray,
    inside: np.ndarray,
    base_T_flange: np.ndarray | None,
    base_T_camera: np.ndarray | None,
    hand_eye: np.ndarray | None,
) -> None:
    """Write ``poses.parquet``: one row per posed frame; a missing transform is a null column."""
    n = int(np.count_nonzero(inside))

    def column(matrices: np.ndarray | None) -> pa.Array:
        return pa.nulls(n, MATRIX) if matrices is None else pa.array(list(matrices.reshape(-1, 16)), MATRIX)

    columns: dict[str, pa.Array] = {
        "index": pa.array(np.flatnonzero(inside), pa.int32()),
        "stamp_ns": pa.array(camera_stamps[inside], pa.int64()),
        "robot_stamp_ns": pa.array(robot_stamps[inside], pa.int64()),
        "base_T_flange": column(base_T_flange),
        "base_T_camera": column(base_T_camera),
    }
    metadata = {"flange_T_camera": json.dumps(None if hand_eye is None else hand_eye.reshape(-1).tolist())}
    _write_table(path, pa.table(columns), metadata)


def _poses_from_tf(settings: IngestSettings, topics: TopicChoice, meta: _Metadata, rec: Recording) -> bool:
    """Whether poses come from the transform tree: asked for, or ``auto`` with /tf but no joint states."""
    if settings.poses == "joints":
        return False
    if settings.poses == "tf":
        if not meta.tf_buffer.frames:
            raise IngestError(
                f"{rec.path}: --poses tf but the recording has no transforms (tf2_msgs/msg/TFMessage on /tf "
                "or /tf_static)"
            )
        return True
    no_joints = topics.joint_states is None or not (meta.joints.stamps or meta.joints.skipped)
    return no_joints and topics.tf is not None and bool(meta.tf_buffer.frames)


def _write_tf_poses(
    path: Path,
    rec: Recording,
    frame_stamps: list[int],
    settings: IngestSettings,
    meta: _Metadata,
    camera: CameraIntrinsics,
    summary: IngestSummary,
) -> tuple[int, dict[str, Any], str]:
    """Pose the frames from the /tf and /tf_static chain.

    Returns:
        The number of poses, the /tf counts for the manifest, and the hand-eye source.
    """
    camera_frame = settings.camera_frame or camera.frame_id
    if not camera_frame:
        raise IngestError(
            f"{rec.path}: camera_info has no frame_id, so the camera end of the /tf chain is unknown; "
            "name it with --camera-frame"
        )
    hand_eye = (
        None
        if settings.flange_T_camera is None
        else np.asarray(settings.flange_T_camera, dtype=np.float64).reshape(4, 4)
    )
    camera_stamps = np.asarray(frame_stamps, dtype=np.int64)
    robot_stamps = camera_stamps + round(settings.time_offset_s * 1e9)
    found = tf_poses(
        meta.tf_buffer,
        settings.base_frame,
        settings.flange_frame,
        camera_frame,
        hand_eye,
        robot_stamps,
        f"{rec.path}: /tf",
    )
    _write_pose_table(
        path,
        camera_stamps,
        robot_stamps,
        found.inside,
        found.base_T_flange,
        found.base_T_camera,
        found.flange_T_camera,
    )
    outside = int(np.count_nonzero(~found.inside))
    if outside:
        edges = ", ".join(
            f"{name} ({n} frames; samples {_span(meta.tf_buffer, name)})" for name, n in found.missing.items()
        )
        summary.warnings.append(
            f"{outside} of {len(frame_stamps)} frames lie outside the /tf data at their stamps and have no "
            f"pose (not extrapolated): {edges}"
        )
    counts = {
        "pose_source": f"/tf {found.chain}",
        "frames_outside_tf_data": outside,
        "frames_outside_tf_edges": found.missing,
        "tf_edges": {edge.name: len(edge.stamps) for edge in meta.tf_buffer.edges.values()},
    }
    return int(np.count_nonzero(found.inside)), counts, found.hand_eye_source


def _span(buffer: TransformBuffer, name: str) -> str:
    edge = next(e for e in buffer.edges.values() if e.name == name)
    return f"{edge.stamps[0] / 1e9:.3f} .. {edge.stamps[-1] / 1e9:.3f} s"
