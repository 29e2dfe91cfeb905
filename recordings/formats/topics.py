"""Find the topics ingest needs, by message type and name, unless the user names them."""

from __future__ import annotations

import re
from dataclasses import dataclass

from cellscan.recordings.formats.depth import COMPRESSED_IMAGE, IMAGE
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.formats.reader import Recording

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
JOINT_STATE = "sensor_msgs/msg/JointState"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")  # tf/tfMessage: ROS 1 before tf2
STRING = "std_msgs/msg/String"
FLOAT32 = "std_msgs/msg/Float32"
# realsense-viewer option topics; the name used spaces before mid-2019 and underscores since.
DEPTH_UNITS = re.compile(r"/option/Depth[ _]Units/value$")
NOT_DEPTH = ("color", "infra", "rgb", "confidence")


@dataclass(frozen=True)
class TopicOverrides:
    """Topics named by the user (CLI or cell config); None means "find it"."""

    depth: str | None = None
    camera_info: str | None = None
    joint_states: str | None = None


@dataclass(frozen=True)
class TopicChoice:
    """The topics ingest reads. Optional ones are None when the recording lacks them."""

    depth: str
    camera_info: str
    joint_states: str | None
    tf_static: str | None
    tf: str | None
    robot_description: str | None
    depth_units: str | None

    def metadata_topics(self) -> list[str]:
        """Every chosen topic except the depth images, read in ingest's first pass."""
        names = [
            self.camera_info,
            self.joint_states,
            self.tf_static,
            self.tf,
            self.robot_description,
            self.depth_units,
        ]
        return [n for n in names if n is not None]


def _of_type(rec: Recording, *msgtypes: str) -> list[str]:
    return sorted(name for name, info in rec.topics.items() if info.msgtype in msgtypes)


def _check(rec: Recording, topic: str, msgtypes: tuple[str, ...], what: str) -> str:
    info = rec.topics.get(topic)
    if info is None:
        raise RecordingContentError(f"{rec.path}: no topic {topic} ({what}) in this recording")
    if info.msgtype not in msgtypes:
        raise RecordingContentError(
            f"{rec.path}: topic {topic} ({what}) has type {info.msgtype}; expected {' or '.join(msgtypes)}"
        )
    return topic


def _depth_rank(rec: Recording, name: str) -> tuple[int, int, int]:
    low = name.lower()
    raw = 0 if rec.topics[name].msgtype == IMAGE else 1
    aligned = 1 if "aligned" in low else 0  # reprojected into the colour camera: less faithful
    kind = 0 if "image_rect_raw" in low else 1 if "image_raw" in low else 2
    return raw, aligned, kind


def find_depth(rec: Recording) -> str:
    """Pick the depth image topic: native depth before aligned, raw before compressed."""
    candidates = [
        n
        for n in _of_type(rec, IMAGE, COMPRESSED_IMAGE)
        if "depth" in n.lower() and not any(w in n.lower() for w in NOT_DEPTH)
    ]
    if not candidates:
        images = _of_type(rec, IMAGE, COMPRESSED_IMAGE)
        raise RecordingContentError(
            f"{rec.path}: no depth image topic (sensor_msgs/Image or CompressedImage with 'depth' in its "
            "name); "
            f"image topics: {images or 'none'}; name one with --depth-topic"
        )
    best = min(_depth_rank(rec, n) for n in candidates)
    chosen = [n for n in candidates if _depth_rank(rec, n) == best]
    if len(chosen) > 1:
        raise RecordingContentError(
            f"{rec.path}: several depth topics fit equally well ({', '.join(chosen)}); "
            "name one with --depth-topic"
        )
    return chosen[0]


def _shared_prefix(a: str, b: str) -> int:
    n = 0
    for x, y in zip(a.split("/"), b.split("/"), strict=False):
        if x != y:
            break
        n += 1
    return n


def find_camera_info(rec: Recording, depth: str) -> str:
    """Pick the CameraInfo topic that shares the longest namespace with the depth topic."""
    infos = _of_type(rec, CAMERA_INFO)
    if not infos:
        raise RecordingContentError(
            f"{rec.path}: no sensor_msgs/CameraInfo topic; ingest needs the depth intrinsics "
            "(name one with --camera-info-topic)"
        )
    best = max(_shared_prefix(depth, n) for n in infos)
    chosen = [n for n in infos if _shared_prefix(depth, n) == best]
    if len(chosen) > 1:
        raise RecordingContentError(
            f"{rec.path}: cannot tell which camera_info belongs to {depth} ({', '.join(chosen)}); "
            "name one with --camera-info-topic"
        )
    return chosen[0]


def _optional(rec: Recording, msgtypes: tuple[str, ...], preferred: str) -> str | None:
    names = _of_type(rec, *msgtypes)
    if preferred in names:
        return preferred
    return names[0] if len(names) == 1 else None


def find_joint_states(rec: Recording) -> str | None:
    """Pick the JointState topic: ``/joint_states`` or the only one; None when there is none."""
    names = _of_type(rec, JOINT_STATE)
    chosen = _optional(rec, (JOINT_STATE,), "/joint_states")
    if chosen is None and names:
        raise RecordingContentError(
            f"{rec.path}: several JointState topics ({', '.join(names)}); name one with --joint-topic"
        )
    return chosen


def find_tf(rec: Recording) -> str | None:
    """Pick the dynamic transform topic: ``/tf``, or the only ``TFMessage`` topic besides ``/tf_static``."""
    names = [n for n in _of_type(rec, *TF_TYPES) if n != "/tf_static"]
    if "/tf" in names:
        return "/tf"
    return names[0] if len(names) == 1 else None


def find_depth_units(rec: Recording, depth: str) -> str | None:
    """Find the realsense-viewer Depth Units option of the sensor that recorded ``depth``."""
    options = [n for n in _of_type(rec, FLOAT32) if DEPTH_UNITS.search(n)]
    if not options:
        return None
    return max(options, key=lambda n: _shared_prefix(depth, n))


def choose_topics(rec: Recording, overrides: TopicOverrides) -> TopicChoice:
    """Resolve every topic ingest reads.

    Raises:
        RecordingContentError: A required topic is missing or ambiguous, or an override does not exist or
            has the wrong type.
    """
    depth = (
        _check(rec, overrides.depth, (IMAGE, COMPRESSED_IMAGE), "depth")
        if overrides.depth
        else find_depth(rec)
    )
    info = (
        _check(rec, overrides.camera_info, (CAMERA_INFO,), "camera_info")
        if overrides.camera_info
        else find_camera_info(rec, depth)
    )
    joints = (
        _check(rec, overrides.joint_states, (JOINT_STATE,), "joint states")
        if overrides.joint_states
        else find_joint_states(rec)
    )
    description = "/robot_description" if rec.topics.get("/robot_description") else None
    if description and rec.topics[description].msgtype != STRING:
        description = None
    return TopicChoice(
        depth=depth,
        camera_info=info,
        joint_states=joints,
        tf_static=_optional(rec, TF_TYPES, "/tf_static") if "/tf_static" in rec.topics else None,
        tf=find_tf(rec),
        robot_description=description,
        depth_units=find_depth_units(rec, depth),
    )
