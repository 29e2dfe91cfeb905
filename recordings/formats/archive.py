"""Read a ROS-Industrial ``industrial_reconstruction`` archive folder as a recording.

What the archive holds, from that project's source (repository ``ros-industrial/industrial_reconstruction``):

- ``industrial_reconstruction/industrial_reconstruction/industrial_reconstruction.py``,
  ``IndustrialReconstruction.archiveData``: for each kept frame ``s`` it writes
  ``depth/%06d.png`` (``o3d.io.write_image`` of the depth image converted by cv_bridge as ``16UC1``:
  a 16-bit grayscale PNG of the camera's raw counts), ``color/%06d.jpg`` and ``pose/%06d.pose``
  (``write_pose``), and ``camera_intrinsic.json`` (``save_intrinsic_as_json``) beside them; it also
  writes ``integrated.ply`` (its TSDF mesh). The depth scale is not archived: it is a parameter of the
  reconstruction request (``rgbd_params.depth_scale``, default 1000 counts per metre, i.e. mm).
- The pose is ``buffer.lookup_transform(relative_frame, tracking_frame, rgb_stamp)`` made a 4x4
  matrix: ``relative_frame_T_tracking_frame`` (the camera in the world/base frame; the TSDF integration
  takes its inverse as the extrinsic). Neither frame name is archived, nor any stamp; frames are kept
  only after the first 30 and when the camera moved far enough, so the index is not a clock.
- ``write_pose`` and ``save_intrinsic_as_json`` live in the ``utility/file.py`` module it imports (the
  stored copy is ``open3d_interface/src/open3d_interface/utility/file.py``, identical functions):
  the pose is four lines of four ``%.8f`` numbers, row-major; the JSON is ``{"width", "height",
  "intrinsic_matrix"}`` with the matrix as 9 numbers, column-major (``fx, 0, 0, 0, fy, 0, cx, cy, 1``),
  Open3D's ``PinholeCameraIntrinsic`` layout, with no distortion.
- ``archive_player.py`` replays it in file-number order on ``/tf`` (``relative_frame ->
  tracking_frame``), a depth ``Image`` (``16UC1``) and ``CameraInfo`` built from the JSON.

This reader presents the folder the same way, as messages ingest already reads: ``/camera/depth/image``
(``sensor_msgs/Image`` ``16UC1``), one ``/camera/depth/camera_info`` and ``/tf`` with ``base_link ->
camera_depth_optical_frame`` per frame, so ingest poses the frames from ``/tf``. Frame ``n`` (its file
number) is stamped ``n / 30`` s, a synthetic clock that a note states. Colour images are not read.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from cellscan.recordings.formats.errors import ArchiveFormatError
from cellscan.recordings.formats.reader import Recording, TopicInfo, one_line
from cellscan.recordings.formats.writer import camera_info

INTRINSIC_FILE = "camera_intrinsic.json"
DEPTH_TOPIC = "/camera/depth/image"
INFO_TOPIC = "/camera/depth/camera_info"
TF_TOPIC = "/tf"
BASE_FRAME = "base_link"
CAMERA_FRAME = "camera_depth_optical_frame"
FRAME_RATE_HZ = 30.0
"""The synthetic clock: the archive keeps no stamps (the realsense-ros default rate)."""


def is_archive(path: Path) -> bool:
    """Whether a folder is laid out as an industrial_reconstruction archive."""
    return (path / INTRINSIC_FILE).is_file() and (path / "depth").is_dir()


def _stamp_ns(number: int) -> int:
    return round(number * 1e9 / FRAME_RATE_HZ)


def _numbered(folder: Path, suffix: str) -> dict[int, Path]:
    """Files ``NNNNNN<suffix>`` in a folder by number; any other file with the suffix is an error."""
    files: dict[int, Path] = {}
    if not folder.is_dir():
        return files
    for file in sorted(folder.iterdir()):
        if file.suffix != suffix:
            continue
        if not file.stem.isdigit():
            raise ArchiveFormatError(f"{file}: not a numbered frame; expected a name like 000000{suffix}")
        files[int(file.stem)] = file
    return files


def read_intrinsic(path: Path) -> tuple[int, int, np.ndarray]:
    """Read ``camera_intrinsic.json``: width, height and the row-major 3x3 K.

    Raises:
        ArchiveFormatError: Not JSON, or not positive ``width``/``height`` and 9 finite numbers.
    """
    try:
        data = json.loads(path.read_text())
        width, height = data["width"], data["height"]
        values = [float(v) for v in data["intrinsic_matrix"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArchiveFormatError(
            f"{path}: cannot read ({one_line(exc)}); expected JSON with width, height and intrinsic_matrix "
            "(9 numbers, column-major)"
        ) from exc
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ArchiveFormatError(f"{path}: width {width!r}, height {height!r}; expected positive integers")
    if len(values) != 9 or not all(math.isfinite(v) for v in values):
        raise ArchiveFormatError(
            f"{path}: intrinsic_matrix {values}; expected 9 finite numbers (column-major)"
        )
    return width, height, np.asarray(values).reshape(3, 3, order="F")


def read_pose(path: Path) -> np.ndarray:
    """Read a ``.pose`` file: 16 numbers, row-major, a rigid ``relative_frame_T_tracking_frame``.

    Raises:
        ArchiveFormatError: Not 16 finite numbers, or not a rigid transform.
    """
    try:
        values = [float(v) for v in path.read_text().split()]
    except (OSError, ValueError) as exc:
        raise ArchiveFormatError(
            f"{path}: cannot read ({one_line(exc)}); expected a 4x4 matrix as 4 lines of 4 numbers"
        ) from exc
    if len(values) != 16 or not all(math.isfinite(v) for v in values):
        raise ArchiveFormatError(
            f"{path}: holds {len(values)} numbers; expected a 4x4 matrix as 4 lines of 4 finite numbers"
        )
    pose = np.asarray(values).reshape(4, 4)
    rotation = pose[:3, :3]
    # The writer prints 8 decimals, so a rigid pose is orthonormal to about 1e-8.
    if not (
        np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6)
        and np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
    ):
        raise ArchiveFormatError(f"{path}: not a rigid transform; expected a rotation and last row 0 0 0 1")
    return pose


def read_depth_png(path: Path) -> np.ndarray:
    """Read one depth PNG as uint16 counts.

    Raises:
        ArchiveFormatError: Not a PNG, or not 16-bit grayscale.
    """
    from PIL import Image as PILImage

    try:
        with PILImage.open(path) as png:
            mode, values = png.mode, np.array(png)
    except Exception as exc:  # Pillow raises many types for a bad file
        raise ArchiveFormatError(f"{path}: cannot read as PNG ({one_line(exc)})") from exc
    if not mode.startswith("I;16") or values.ndim != 2:
        raise ArchiveFormatError(f"{path}: {mode} image; expected a 16-bit grayscale PNG (depth counts)")
    return values.astype(np.uint16)


class ArchiveRecording(Recording):
    """An industrial_reconstruction archive folder, read as depth, camera_info and /tf messages."""

    def __init__(self, path: Path) -> None:
        super().__init__(path=path, format="industrial_reconstruction archive")
        self._width, self._height, self._k = read_intrinsic(path / INTRINSIC_FILE)
        self._depth = _numbered(path / "depth", ".png")
        poses = _numbered(path / "pose", ".pose")
        if not self._depth:
            raise ArchiveFormatError(
                f"{path / 'depth'}: no depth images; expected 000000.png, 000001.png, ..."
            )
        missing = sorted(set(self._depth) - set(poses))
        if missing:
            raise ArchiveFormatError(
                f"{path / 'pose'}: no {missing[0]:06d}.pose for depth/{missing[0]:06d}.png; "
                "expected one pose per depth image"
            )
        self._poses = {n: poses[n] for n in self._depth}
        n = len(self._depth)
        self.topics = {
            DEPTH_TOPIC: TopicInfo(DEPTH_TOPIC, "sensor_msgs/msg/Image", n),
            INFO_TOPIC: TopicInfo(INFO_TOPIC, "sensor_msgs/msg/CameraInfo", 1),
            TF_TOPIC: TopicInfo(TF_TOPIC, "tf2_msgs/msg/TFMessage", n),
        }
        numbers = sorted(self._depth)
        self.start_ns, self.end_ns = _stamp_ns(numbers[0]), _stamp_ns(numbers[-1])
        self.notes.append(
            f"the archive keeps no stamps: frame N (its file number) is stamped N / {FRAME_RATE_HZ:g} s; "
            f"poses are /tf {BASE_FRAME} -> {CAMERA_FRAME} (the archive's relative and tracking frames)"
        )
        self._store = get_typestore(Stores.ROS2_HUMBLE)

    def close(self) -> None:
        """Nothing stays open: each file is read when its message is."""

    def _msg(self, msgtype: str, **fields: Any) -> Any:
        return self._store.types[msgtype](**fields)

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        stamp = self._msg("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
        return self._msg("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)

    def _camera_info(self, stamp_ns: int) -> Any:
        header = self._header(stamp_ns, CAMERA_FRAME)
        return camera_info(self._msg, header, self._width, self._height, self._k, np.zeros(5), "plumb_bob")

    def _tf(self, stamp_ns: int, pose: np.ndarray) -> Any:
        x, y, z, w = (float(v) for v in Rotation.from_matrix(pose[:3, :3]).as_quat())
        tx, ty, tz = (float(v) for v in pose[:3, 3])
        transform = self._msg(
            "geometry_msgs/msg/Transform",
            translation=self._msg("geometry_msgs/msg/Vector3", x=tx, y=ty, z=tz),
            rotation=self._msg("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w),
        )
        stamped = self._msg(
            "geometry_msgs/msg/TransformStamped",
            header=self._header(stamp_ns, BASE_FRAME),
            child_frame_id=CAMERA_FRAME,
            transform=transform,
        )
        return self._msg("tf2_msgs/msg/TFMessage", transforms=[stamped])

    def _image(self, stamp_ns: int, depth: np.ndarray) -> Any:
        pixels = depth.astype("<u2")
        return self._msg(
            "sensor_msgs/msg/Image",
            header=self._header(stamp_ns, CAMERA_FRAME),
            height=pixels.shape[0],
            width=pixels.shape[1],
            encoding="16UC1",
            is_bigendian=0,
            step=pixels.shape[1] * 2,
            data=pixels.reshape(-1).view(np.uint8),
        )

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        for i, number in enumerate(sorted(self._depth)):
            stamp = _stamp_ns(number)
            if i == 0 and INFO_TOPIC in topics:
                yield INFO_TOPIC, stamp, self._camera_info(stamp)
            if TF_TOPIC in topics:
                yield TF_TOPIC, stamp, self._tf(stamp, read_pose(self._poses[number]))
            if DEPTH_TOPIC in topics:
                yield DEPTH_TOPIC, stamp, self._image(stamp, read_depth_png(self._depth[number]))
