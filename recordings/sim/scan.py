"""Simulated captures: a scene, a trajectory and the simulated cell, recorded through ``capture``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from cellscan.recordings.drivers.capture import CaptureSettings, CaptureStats, capture
from cellscan.recordings.formats.writer import Format, RecordingWriter
from cellscan.recordings.geometry.surface import Surface
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory
from cellscan.recordings.sim import scenes, scripted
from cellscan.recordings.sim.cell import KinematicErrors, make_cell
from cellscan.recordings.sim.choices import Kind, Pace
from cellscan.recordings.sim.depth_camera import DepthNoiseModel
from cellscan.recordings.sim.errors import SceneError
from cellscan.recordings.sim.synthetic import OPTICAL_FRAME
from cellscan.recordings.sim.truth import write_truth

# D415 depth intrinsics of the two recommended modes (facts.md); other sizes scale from 848x480.
D415_MODES = {(1280, 720): (896.1, 637.0, 363.9), (848, 480): (594.0, 422.0, 242.0)}


def d415_intrinsics(width: int, height: int) -> CameraIntrinsics:
    """Typical D415 depth intrinsics for a resolution (rectified depth: no distortion)."""
    f, cx, cy = D415_MODES.get((width, height), (594.0 * width / 848, (width - 1) / 2, (height - 1) / 2))
    return CameraIntrinsics(width, height, f, f, cx, cy, "plumb_bob", (0.0,) * 5, OPTICAL_FRAME)


@dataclass(frozen=True)
class SimScanSpec:
    """What to simulate.

    Attributes:
        scene: Scene name (:data:`cellscan.recordings.sim.choices.SCENES`); parts sit on the table.
        kind: Scripted trajectory: an arc or raster over the part, or calibration stops over the table.
        width: Depth image width.
        height: Depth image height.
        fps: Camera frame rate.
        joint_rate_hz: Joint-state rate.
        noise: Depth model.
        errors: Kinematic error model.
        flange_T_camera: True hand-eye.
        base_T_part: Where the part (and the table top) is in the robot base frame.
        speed_m_s: Camera speed along scan paths.
        standoff_m: Camera distance to the surface.
        seed: Noise seed.
        pace: Virtual-time pacing.
        defect: A bump ``(x, y, z, radius, height)`` (m, part frame) put on the part in the simulated
            world only: a spherical cap of that base radius and height on the part's surface nearest
            ``(x, y, z)``, along its normal (negative height: a dent). The part's STL, the reference,
            stays as it is.
    """

    scene: str = "part_a"
    kind: Kind = "arc"
    width: int = 848
    height: int = 480
    fps: float = 30.0
    joint_rate_hz: float = 300.0
    noise: DepthNoiseModel = field(default_factory=DepthNoiseModel)
    errors: KinematicErrors = field(default_factory=KinematicErrors)
    flange_T_camera: np.ndarray = field(default_factory=scripted.DEFAULT_FLANGE_T_CAMERA.copy)
    base_T_part: np.ndarray = field(default_factory=scripted.DEFAULT_BASE_T_PART.copy)
    speed_m_s: float = 0.05
    standoff_m: float = 0.35
    seed: int = 0
    pace: Pace = "fast"
    defect: tuple[float, float, float, float, float] | None = None


def scene_mesh(spec: SimScanSpec) -> o3d.geometry.TriangleMesh:
    """The scene in the robot base frame: the table, and the part on it unless the scene is the table."""
    mesh = scenes.place(scenes.load("table"), spec.base_T_part)
    if spec.scene != "table":
        part = scenes.load(spec.scene)
        if spec.defect is not None:
            part += bump(part, *spec.defect)
        mesh += scenes.place(part, spec.base_T_part)
    return mesh


def bump(
    part: o3d.geometry.TriangleMesh,
    x: float,
    y: float,
    z: float,
    radius: float,
    height: float,
    rings: int = 24,
) -> o3d.geometry.TriangleMesh:
    """A spherical cap on the part's surface nearest ``(x, y, z)``: base radius ``radius``, top ``height``.

    The cap's rim lies in the tangent plane at that point, its apex ``height`` out along the normal
    (inward for a negative height); the part's face stays under it, hidden like the inner faces of
    the scenes' unions.

    Raises:
        SceneError: A radius or height of zero or less (in magnitude), or a height above the radius.
    """
    if radius <= 0 or not 0 < abs(height) <= radius:
        raise SceneError(f"defect: expected 0 < |height| <= radius, got radius {radius} m, height {height} m")
    _, closest, _, normals = Surface(part).exact(np.array([[x, y, z]], dtype=np.float64))
    normal = normals[0] / np.linalg.norm(normals[0])
    h = abs(height)
    sphere = (radius**2 + h**2) / (2 * h)
    theta = np.linspace(0.0, np.arcsin(radius / sphere), rings + 1)[1:]
    phi = np.linspace(0.0, 2 * np.pi, 4 * rings, endpoint=False)
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    local = np.column_stack(
        [
            (sphere * np.sin(tt) * np.cos(pp)).ravel(),
            (sphere * np.sin(tt) * np.sin(pp)).ravel(),
            (sphere * np.cos(tt) - sphere + h).ravel(),
        ]
    )
    local = np.vstack([[0.0, 0.0, h], local])
    local[:, 2] *= np.sign(height)
    n_phi = len(phi)
    triangles = [[0, 1 + (j + 1) % n_phi, 1 + j] for j in range(n_phi)]
    for i in range(rings - 1):
        for j in range(n_phi):
            a, b = 1 + i * n_phi + j, 1 + i * n_phi + (j + 1) % n_phi
            triangles += [[a, b + n_phi, a + n_phi], [a, b, b + n_phi]]
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    frame = np.column_stack([u, np.cross(normal, u), normal])
    cap = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(local @ frame.T + closest[0]),
        o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)),
    )
    cap.compute_triangle_normals()
    return cap


def scripted_trajectory(spec: SimScanSpec, robot: RobotModel) -> JointTrajectory:
    """The scripted trajectory of the spec's scene and kind."""
    if spec.kind == "calibration":
        table_z = float(spec.base_T_part[2, 3])
        centre = (float(spec.base_T_part[0, 3]), float(spec.base_T_part[1, 3]))
        trajectory, _ = scripted.calibration_trajectory(
            robot=robot,
            flange_T_camera=spec.flange_T_camera,
            table_z_m=table_z,
            centre_xy=centre,
            rate_hz=spec.fps,
        )
        return trajectory
    return scripted.scan_trajectory(
        spec.scene,
        robot=robot,
        flange_T_camera=spec.flange_T_camera,
        base_T_part=spec.base_T_part,
        standoff_m=spec.standoff_m,
        speed_m_s=spec.speed_m_s,
        kind=spec.kind,
        rate_hz=spec.fps,
    )


def simulate_capture(
    path: Path,
    spec: SimScanSpec,
    fmt: Format = "ros2-mcap",
    *,
    trajectory: JointTrajectory | None = None,
    max_frames: int | None = None,
    on_frame: Callable[[CaptureStats], None] | None = None,
) -> tuple[CaptureStats, Path]:
    """Capture a simulated scan into ``path`` and write its ground truth beside it.

    Args:
        path: Output recording (must not exist).
        spec: What to simulate.
        fmt: Recording format.
        trajectory: Joint trajectory to execute; default: the spec's scripted one.
        max_frames: Cut the trajectory to this many frames (small test recordings).
        on_frame: Progress callback.

    Returns:
        The capture counts and the ground-truth folder.
    """
    robot = RobotModel.builtin()
    trajectory = trajectory or scripted_trajectory(spec, robot)
    if max_frames is not None:
        trajectory = _cut(trajectory, (max_frames - 1) / spec.fps)
    mesh = scene_mesh(spec)
    cell, camera, robot_driver = make_cell(
        [mesh],
        d415_intrinsics(spec.width, spec.height),
        spec.noise,
        spec.flange_T_camera,
        robot=robot,
        errors=spec.errors,
        fps=spec.fps,
        joint_rate_hz=spec.joint_rate_hz,
        pace=spec.pace,
        seed=spec.seed,
    )
    settings = CaptureSettings(drop_when_full=spec.pace == "realtime", flange_T_camera=spec.flange_T_camera)
    with RecordingWriter(path, fmt) as writer, camera, robot_driver:
        stats = capture(camera, robot_driver, trajectory, writer, robot, settings, on_frame)
    extra = {
        "scene": spec.scene,
        "kind": spec.kind,
        "base_T_part": spec.base_T_part.reshape(-1).tolist(),
        "seed": spec.seed,
        "trajectory_s": trajectory.duration_s,
        "capture": {"frames_written": stats.frames_written, "frames_dropped": stats.frames_dropped},
    }
    if spec.defect is not None:
        extra["defect"] = list(spec.defect)
    return stats, write_truth(path, cell, mesh, extra)


def _cut(trajectory: JointTrajectory, duration_s: float) -> JointTrajectory:
    """The first ``duration_s`` of a trajectory (at least two waypoints)."""
    end = trajectory.t_s[0] + duration_s
    keep = trajectory.t_s < end - 1e-12
    t = np.append(trajectory.t_s[keep], end)
    return JointTrajectory(trajectory.joint_names, t, trajectory.at(t))
