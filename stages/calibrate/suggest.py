"""Poses that make every direction observable: for a refusal's advice and for ``calibrate --suggest``.

Candidate stops look at one point of the plane from tilts about the camera's x and y axes at two
distances. Their views are predicted (a grid of the camera's rays cut with the plane), and stops are
added greedily, each time the one that most shrinks the worst ratio of a parameter's predicted 95 %
bound to its limit, until every hand-eye parameter, the plane and the depth scale are determined.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.recordings.models.kinematics import camera_ik
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.sim import scripted
from cellscan.stages.calibrate.clouds import Joints, View
from cellscan.stages.calibrate.model import HAND_EYE, PLANE, Model, Plane
from cellscan.stages.calibrate.observability import LIMITS_95, observability

Array = npt.NDArray[np.float64]

PLANNING_NOISE = (50e-6, 5e-5, 5e-5)
"""Per-stop scatter assumed when planning (offset m, slopes rad): about what the IRB 2600's repeatability
and a D415's averaged depth leave on a stop of the simulated cell."""

TILTS_DEG = (-25.0, 0.0, 25.0)
STANDOFFS_M = (0.34, 0.42)


@dataclass(frozen=True)
class Stop:
    """A calibration stop: tilts (deg) about the camera's x and y axes and the distance (m)."""

    about_x_deg: float
    about_y_deg: float
    standoff_m: float

    def describe(self) -> str:
        """The stop in words."""
        return (
            f"tilted {self.about_x_deg:+.0f} deg about camera x and {self.about_y_deg:+.0f} deg about "
            f"camera y at {self.standoff_m:.2f} m"
        )


def predicted_view(
    camera: CameraIntrinsics, base_T_camera: Array, plane: Plane, q: Array, label: str, grid: int = 24
) -> View:
    """The plane's points a camera at ``base_T_camera`` would see (a ``grid`` x ``grid`` set of rays)."""
    u = np.linspace(0, camera.width - 1, grid)
    v = np.linspace(0, camera.height - 1, grid)
    uu, vv = np.meshgrid(u, v)
    rays = np.column_stack(
        [(uu.ravel() - camera.cx) / camera.fx, (vv.ravel() - camera.cy) / camera.fy, np.ones(grid * grid)]
    )
    n_cam = base_T_camera[:3, :3].T @ plane.normal
    d_cam = plane.d - plane.normal @ base_T_camera[:3, 3]
    depth = d_cam / (rays @ n_cam)
    points = rays * depth[:, None]
    keep = (depth > 0.2) & (depth < 0.6)
    return View(label, (), False, 0, q, points[keep], int(keep.sum()))


def choose_stops(
    robot: RobotModel,
    camera: CameraIntrinsics,
    flange_T_camera: Array,
    plane: Plane,
    centre: Array,
    existing: Sequence[View] = (),
    joints: Joints | None = None,
    candidates: Sequence[Stop] | None = None,
    max_stops: int = 12,
) -> list[Stop]:
    """The fewest candidate stops that, added to ``existing``, determine every hand-eye parameter.

    Returns:
        The stops in the order chosen (empty when ``existing`` already suffice).
    """
    cands = list(candidates or [Stop(a, b, s) for s in STANDOFFS_M for a in TILTS_DEG for b in TILTS_DEG])
    views: dict[Stop, View] = {}
    seed_q = existing[0].q if existing else scripted.HOME_Q.copy()
    for stop in cands:
        pose = scripted.tilted_camera(centre, stop.standoff_m, stop.about_x_deg, stop.about_y_deg)
        try:
            q = camera_ik(robot, pose, flange_T_camera, seed_q)
        except RecordingError:
            continue
        views[stop] = predicted_view(camera, robot.fk(q) @ flange_T_camera, plane, q, stop.describe())
    joints = joints or Joints(np.array([0, 1], dtype=np.int64), np.zeros((2, len(robot.joint_names))))
    names = (*HAND_EYE, *PLANE, "depth_scale")
    chosen: list[Stop] = []
    current = list(existing)

    def badness(vs: list[View]) -> float:
        model = Model(vs, robot, joints, flange_T_camera, plane, names)
        obs = observability(model, np.zeros(len(names)), noise={"stops": PLANNING_NOISE})
        return max(min(obs.bound95[n] / LIMITS_95[n], 1e6) for n in names)

    while len(current) < 3 or badness(current) > 1.0:
        if len(chosen) >= max_stops or not views:
            break
        scores = sorted((badness([*current, view]), k, stop) for k, (stop, view) in enumerate(views.items()))
        _, _, best = scores[0]
        chosen.append(best)
        current.append(views.pop(best))
    return chosen


def suggest_trajectory(
    robot: RobotModel,
    camera: CameraIntrinsics,
    flange_T_camera: Array,
    plane_z_m: float,
    centre_xy: tuple[float, float],
    rate_hz: float = 30.0,
) -> tuple[list[Stop], object]:
    """The fewest stops that determine every direction, and the trajectory visiting them."""
    plane = Plane(np.array([0.0, 0.0, 1.0]), plane_z_m)
    centre = np.array([centre_xy[0], centre_xy[1], plane_z_m])
    stops = choose_stops(robot, camera, flange_T_camera, plane, centre)
    trajectory, _ = scripted.calibration_stops_trajectory(
        [(s.about_x_deg, s.about_y_deg, s.standoff_m) for s in stops],
        robot=robot,
        flange_T_camera=flange_T_camera,
        table_z_m=plane_z_m,
        centre_xy=centre_xy,
        rate_hz=rate_hz,
    )
    return stops, trajectory
