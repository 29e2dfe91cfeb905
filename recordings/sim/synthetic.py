"""An analytic synthetic scan: the built-in robot sweeps a depth camera over a table plane.

Depth is rendered exactly (ray-plane intersection through the same camera model ingest uses), then
optionally perturbed with axial Gaussian noise that grows with z^2 (Intel's RMS model) and quantised to
the depth unit. Joint states are published on the robot clock; the truth (hand-eye, table height,
camera poses) comes back to the caller, so tests and benchmarks can check ingest end to end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cellscan.recordings.formats.writer import Format, RecordingWriter
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.robot import RobotModel

DEPTH_TOPIC = "/camera/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/camera/depth/camera_info"
OPTICAL_FRAME = "camera_depth_optical_frame"
# camera_link -> optical: the REP 103 rotation from a body frame (x forward) to an optical frame (z forward).
LINK_T_OPTICAL = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0, 0, 0, 1.0]]
)
D415_SUBPIXEL, D415_BASELINE_M = 0.08, 0.055


def pose(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> np.ndarray:
    """Homogeneous transform from a translation (m) and roll-pitch-yaw (rad, extrinsic xyz)."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    out[:3, 3] = xyz
    return out


@dataclass(frozen=True)
class PlaneScanSpec:
    """What to simulate.

    Attributes:
        frames: Number of depth frames.
        width: Image width (the intrinsics scale from the D415's 848x480 figures).
        height: Image height.
        fps: Frame rate.
        joint_rate_hz: Joint-state rate; a multiple of fps puts a sample at every frame stamp.
        standoff_m: Camera height above the table at the middle of the sweep.
        noise_scale: Multiplier of the D415 RMS depth noise (0: exact depth).
        depth_unit_m: Metres per uint16 count (realsense-ros: 0.001).
        seed: Noise seed.
        flange_T_link: Hand-eye from tool0 to camera_link (the optical frame follows by REP 103).
        start_ns: First frame stamp.
    """

    frames: int = 60
    width: int = 848
    height: int = 480
    fps: float = 30.0
    joint_rate_hz: float = 300.0
    standoff_m: float = 0.38
    noise_scale: float = 1.0
    depth_unit_m: float = 0.001
    seed: int = 0
    flange_T_link: np.ndarray = field(
        default_factory=lambda: pose((0.0, 0.035, 0.06), (0.0, -np.pi / 2, 0.02))
    )
    start_ns: int = 1_700_000_000 * 10**9


@dataclass(frozen=True)
class PlaneScanTruth:
    """The ground truth of a synthetic scan."""

    camera: CameraIntrinsics
    flange_T_camera: np.ndarray
    table_z_m: float
    stamps_ns: np.ndarray
    base_T_camera: np.ndarray


def intrinsics(width: int, height: int) -> CameraIntrinsics:
    """D415-like depth intrinsics scaled from 848x480 (fx = fy = 594, centred principal point)."""
    f = 594.0 * width / 848.0
    return CameraIntrinsics(
        width, height, f, f, (width - 1) / 2, (height - 1) / 2, "plumb_bob", (0.0,) * 5, OPTICAL_FRAME
    )


def joint_trajectory(t: np.ndarray) -> np.ndarray:
    """A smooth sweep with the tool pointing down and tilting about two axes (rad, (N, 6))."""
    q2, q3 = 0.30 + 0.05 * np.sin(0.7 * t), 0.10 + 0.04 * np.sin(0.5 * t)
    q5 = np.pi / 2 - q2 - q3 + 0.20 * np.sin(0.9 * t)  # tool z points down, tilted about y
    return np.column_stack(
        [0.25 * np.sin(0.6 * t), q2, q3, 0.15 * np.sin(0.8 * t), q5, 0.3 * np.sin(0.4 * t)]
    )


def render(camera: CameraIntrinsics, base_T_camera: np.ndarray, table_z: float) -> np.ndarray:
    """Exact z-depth (m) of the plane z = table_z seen from ``base_T_camera``; 0 where not hit."""
    rays = camera.rays.reshape(-1, 3) @ base_T_camera[:3, :3].T  # direction per unit optical depth
    origin_z = base_T_camera[2, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (table_z - origin_z) / rays[:, 2]
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).reshape(camera.height, camera.width)


def noisy_counts(
    depth: np.ndarray, camera: CameraIntrinsics, spec: PlaneScanSpec, rng: np.random.Generator
) -> np.ndarray:
    """Add z^2-growing axial noise and quantise to uint16 depth units (0 stays 0)."""
    sigma = spec.noise_scale * depth**2 * D415_SUBPIXEL / (camera.fx * D415_BASELINE_M)
    noisy = depth + sigma * rng.standard_normal(depth.shape)
    counts = np.rint(noisy / spec.depth_unit_m)
    return np.where(depth > 0, np.clip(counts, 1, 65535), 0).astype(np.uint16)


def write_plane_scan(
    path: Path, spec: PlaneScanSpec = PlaneScanSpec(), fmt: Format = "ros2-mcap"
) -> PlaneScanTruth:
    """Write a synthetic scan of a table plane and return its truth.

    Args:
        path: Output recording (must not exist).
        spec: What to simulate.
        fmt: Recording format.

    Returns:
        The ground truth.
    """
    robot, camera = RobotModel.builtin(), intrinsics(spec.width, spec.height)
    flange_T_camera = spec.flange_T_link @ LINK_T_OPTICAL
    frame_t = np.arange(spec.frames) / spec.fps
    stamps = spec.start_ns + np.rint(frame_t * 1e9).astype(np.int64)
    base_T_camera = robot.fk(joint_trajectory(frame_t)) @ flange_T_camera
    table_z = float(base_T_camera[spec.frames // 2, 2, 3] - spec.standoff_m)
    rng = np.random.default_rng(spec.seed)
    with RecordingWriter(path, fmt) as writer:
        _write_static(writer, robot, spec, stamps[0])
        _write_joints(writer, robot, spec, frame_t[-1])
        for stamp, pose_ in zip(stamps, base_T_camera, strict=True):
            writer.write_camera_info(
                INFO_TOPIC,
                int(stamp),
                width=camera.width,
                height=camera.height,
                K=_k(camera),
                D=camera.distortion,
                frame_id=OPTICAL_FRAME,
            )
            counts = noisy_counts(render(camera, pose_, table_z), camera, spec, rng)
            writer.write_depth(DEPTH_TOPIC, int(stamp), counts, frame_id=OPTICAL_FRAME)
    return PlaneScanTruth(camera, flange_T_camera, table_z, stamps, base_T_camera)


def _k(camera: CameraIntrinsics) -> np.ndarray:
    return np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])


def _write_static(writer: RecordingWriter, robot: RobotModel, spec: PlaneScanSpec, stamp: int) -> None:
    writer.write_string("/robot_description", stamp, robot.urdf_text)
    chain = [("tool0", "camera_link", spec.flange_T_link), ("camera_link", OPTICAL_FRAME, LINK_T_OPTICAL)]
    writer.write_tf(stamp, chain, static=True)


def _write_joints(writer: RecordingWriter, robot: RobotModel, spec: PlaneScanSpec, last_t: float) -> None:
    step = 1.0 / spec.joint_rate_hz
    t = np.arange(-0.1, last_t + 0.1 + step / 2, step)
    t = np.rint(t * spec.joint_rate_hz) / spec.joint_rate_hz  # exact multiples: samples land on frames
    for ti, q in zip(t, joint_trajectory(t), strict=True):
        writer.write_joint_state("/joint_states", spec.start_ns + round(ti * 1e9), robot.joint_names, q)
