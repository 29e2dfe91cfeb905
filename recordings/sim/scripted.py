"""Scripted joint trajectories for the simulated cell, until the plan stage supplies planned ones.

:func:`scan_trajectory` sweeps the camera over a part at a standoff: ``"arc"`` passes go across the part's
long (y) axis, coming over its top and rounding both y ends down to 35 deg elevation, so the ends and sides
are seen obliquely (consecutive passes, 180 mm or less apart in x, join at that lowest view); ``"raster"``
passes look straight down and join with half-circle turns. The camera follows the surface: along the
guide path a small bundle of rays parallel to the optical axis is cast at the part mesh; the camera sits
``standoff_m`` from the surface on its axis, but backs off where any ray of the bundle would see a surface
closer than :data:`MIN_RANGE_M` (a boss next to a pocket), and the result is smoothed. Where relief exceeds
the 30-45 cm band (part A's tower) the axis then sees the lower surface from beyond 45 cm. Waypoints 10 mm
apart are solved by :func:`~.kinematics.camera_ik`, from the middle of the path outwards,
each seeded by its neighbour so the joints stay on one branch; a cubic spline through them is sampled at
``rate_hz`` with a constant camera speed and 1 s cosine ramps at both ends.

:func:`calibration_trajectory` stops the camera above the table, looking at one point from a grid of tilts
about the camera x and y axes (the tens of degrees about two axes that hand-eye calibration from one plane
needs), dwelling at each stop and moving between stops with a cosine blend in joint space.

Both check every sample against the joint limits and velocity limits of the robot model.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d, minimum_filter1d
from scipy.spatial.transform import Rotation

from cellscan.recordings.models.errors import IKError
from cellscan.recordings.models.kinematics import camera_ik, look_at
from cellscan.recordings.models.robot import RobotModel
from cellscan.recordings.models.trajectory import JointTrajectory
from cellscan.recordings.sim import scenes
from cellscan.recordings.sim.choices import SCENES
from cellscan.recordings.sim.errors import ScriptedTrajectoryError
from cellscan.recordings.sim.synthetic import LINK_T_OPTICAL, pose

Array = npt.NDArray[np.float64]

DEFAULT_FLANGE_T_LINK: Array = pose((0.0, 0.035, 0.06), (0.0, -np.pi / 2, 0.0))
"""tool0 -> camera_link of the default D415 mount: 60 mm out along tool0 z, 35 mm to the side (tool0 y),
camera_link x (the viewing direction) along tool0 z."""

DEFAULT_FLANGE_T_CAMERA: Array = DEFAULT_FLANGE_T_LINK @ LINK_T_OPTICAL
"""tool0 -> camera_depth_optical_frame (REP 103: z forward along tool0 z, x = -tool0 y, y = tool0 x)."""

DEFAULT_BASE_T_PART: Array = pose((1.1, 0.0, 0.0), (0.0, 0.0, 0.0))
"""Parts sit on the table top (z = 0 in the base frame) centred 1.1 m in front of the robot, their long
(y) axis across the robot's reach; every scripted scan of parts A-D is reachable from there."""

HOME_Q: Array = np.array([0.0, 0.3, 0.1, 0.0, np.pi / 2 - 0.4, 0.0])
"""A joint vector with the camera looking straight down about 1.1 m in front of the robot."""

ARC_MIN_ELEVATION_DEG = 35.0
"""Lowest viewing elevation of an arc at the part's ends (deg above the horizontal)."""

MIN_RANGE_M = 0.30
"""Closest distance a scan lets any surface near the optical axis come (the seed paper's 30-45 cm band)."""

_GUIDE_STEP_M = 0.005  # spacing of the guide path where rays are cast
_WAYPOINT_STEP_M = 0.010  # spacing of IK waypoints along the camera path
_PASS_SPACING_M = 0.18  # passes this far apart overlap by about a third at 0.35 m (D415 VFOV ~ 44 deg)
_RAY_ORIGIN_M = 1.0  # rays start this far out along the view normal, outside every part
_FOOTPRINT_RADII_M = (0.015, 0.03)  # rings of rays around the optical axis checked for clearance
_CLEARANCE_WINDOW_M = 0.04  # along the path: the clearance holds over this window
_SMOOTH_SIGMA_M = 0.015
_RAMP_S = 1.0
_MAX_WAYPOINT_JUMP_RAD = 0.5  # between 10 mm waypoints: more means IK changed branch


@functools.lru_cache(maxsize=1)
def _builtin_robot() -> RobotModel:
    return RobotModel.builtin()


def _home(robot: RobotModel) -> Array:
    """First IK seed: :data:`HOME_Q` for a six-joint arm, else the middle of the joint ranges."""
    if len(robot.joint_names) == len(HOME_Q):
        return HOME_Q.copy()
    limits = robot.limits
    return np.array([(limits[j].lower + limits[j].upper) / 2 for j in robot.joint_names])


# --------------------------------------------------------------------------------------------------
# Scan trajectories


def scan_trajectory(
    part: str,
    *,
    robot: RobotModel | None = None,
    flange_T_camera: npt.ArrayLike = DEFAULT_FLANGE_T_CAMERA,
    base_T_part: npt.ArrayLike = DEFAULT_BASE_T_PART,
    standoff_m: float = 0.35,
    speed_m_s: float = 0.05,
    kind: Literal["arc", "raster"] = "arc",
    rate_hz: float = 30.0,
) -> JointTrajectory:
    """Joint trajectory that sweeps the camera over a part at a standoff, always looking at the part.

    Args:
        part: A scene of :mod:`cellscan.recordings.sim.scenes` other than ``"table"`` (parts A-D, artefacts).
        robot: The robot model; the built-in ABB IRB 2600 when None.
        flange_T_camera: (4, 4) hand-eye transform tool0 -> optical frame.
        base_T_part: (4, 4) pose of the part frame in the robot base frame.
        standoff_m: Distance from the camera to the surface on its optical axis (m).
        speed_m_s: Camera speed along its path (m/s); turning is limited to speed / standoff (rad/s).
        kind: ``"arc"`` (over the top and round the ends) or ``"raster"`` (looking straight down).
        rate_hz: Sample rate of the returned trajectory.

    Returns:
        The trajectory in ``robot.joint_names`` order, starting and ending at rest.

    Raises:
        ScriptedTrajectoryError: Unknown part or kind, a pose out of reach, or a joint or velocity limit
            violated.
    """
    robot = robot or _builtin_robot()
    label = f"scan_trajectory({part!r}, kind={kind!r})"
    if part not in SCENES or part == "table":
        others = ", ".join(name for name in SCENES if name != "table")
        raise ScriptedTrajectoryError(f"{label}: unknown part; expected one of {others}")
    if kind not in ("arc", "raster"):
        raise ScriptedTrajectoryError(f"{label}: kind must be 'arc' or 'raster'")
    if standoff_m <= 0 or speed_m_s <= 0 or rate_hz <= 0:
        raise ScriptedTrajectoryError(f"{label}: standoff, speed and rate must be positive")
    part_T = np.asarray(base_T_part, dtype=np.float64)
    origins, normals = _guide(scenes.scene_info(part).bbox_m, kind, standoff_m)
    eyes, normals = _follow_surface(scenes.load(part), origins, normals, standoff_m)
    eyes = eyes @ part_T[:3, :3].T + part_T[:3, 3]
    normals = normals @ part_T[:3, :3].T
    path_s = _path_length(eyes, normals, standoff_m)
    wp_s = np.linspace(0.0, path_s[-1], max(2, int(np.ceil(path_s[-1] / _WAYPOINT_STEP_M)) + 1))
    wp_eyes = np.column_stack([np.interp(wp_s, path_s, eyes[:, k]) for k in range(3)])
    wp_normals = np.column_stack([np.interp(wp_s, path_s, normals[:, k]) for k in range(3)])
    hint = _radial_hint(part_T)
    cameras = np.stack([look_at(e, e - n, hint) for e, n in zip(wp_eyes, wp_normals, strict=True)])
    q_wp = _solve_path(robot, cameras, np.asarray(flange_T_camera, dtype=np.float64), label)
    t_s, s_t = _time_law(float(wp_s[-1]), speed_m_s, rate_hz)
    positions = CubicSpline(wp_s, q_wp, axis=0)(s_t)
    trajectory = JointTrajectory(robot.joint_names, t_s, np.asarray(positions, dtype=np.float64))
    _check_limits(robot, trajectory, label)
    return trajectory


def _passes(extent: float) -> Array:
    """Offsets of passes spread evenly over ``extent``, at most ``_PASS_SPACING_M`` apart."""
    count = max(1, int(np.ceil(extent / _PASS_SPACING_M - 1e-9)))
    return np.asarray((np.arange(count) - (count - 1) / 2) * extent / count, dtype=np.float64)


def _guide(bbox_m: tuple[float, float, float], kind: str, standoff_m: float) -> tuple[Array, Array]:
    """Ray origins and outward view normals (part frame), every ``_GUIDE_STEP_M`` of nominal camera path."""
    half_y, height = bbox_m[1] / 2, bbox_m[2]
    xs = _passes(bbox_m[0])
    # Raster passes stop short of the ends, so the half-circle turns stay over the part.
    raster_y = max(half_y - (xs[1] - xs[0]) / 2, half_y / 2) if len(xs) > 1 else half_y
    pieces: list[tuple[Array, Array]] = []
    for i, x in enumerate(xs):
        sign = 1.0 if i % 2 == 0 else -1.0
        if kind == "arc":
            pieces += _arc_pass(x, sign, half_y, height, standoff_m)
        else:
            pieces.append(_line((x, -sign * raster_y, height), (x, sign * raster_y, height), (0.0, 0.0, 1.0)))
        if i + 1 < len(xs):
            pieces.append(_turn(x, xs[i + 1], sign * (half_y if kind == "arc" else raster_y), height, kind))
    bases = np.vstack([p[0] for p in pieces])
    normals = np.vstack([p[1] for p in pieces])
    return bases + _RAY_ORIGIN_M * normals, normals


def _arc_pass(
    x: float, sign: float, half_y: float, height: float, standoff_m: float
) -> list[tuple[Array, Array]]:
    low = np.radians(ARC_MIN_ELEVATION_DEG)
    count = max(2, int(np.ceil(standoff_m * (np.pi / 2 - low) / _GUIDE_STEP_M)))
    elevation = np.linspace(low, np.pi / 2, count, endpoint=False)

    def corner(end: float, angles: Array) -> tuple[Array, Array]:
        normals = np.column_stack([np.zeros_like(angles), end * np.cos(angles), np.sin(angles)])
        return np.tile([x, end * half_y, height], (len(angles), 1)), normals

    start, stop = -sign, sign
    return [
        corner(start, elevation),
        _line((x, start * half_y, height), (x, stop * half_y, height), (0.0, 0.0, 1.0)),
        corner(stop, elevation[::-1]),
    ]


def _line(a: Sequence[float], b: Sequence[float], normal: Sequence[float]) -> tuple[Array, Array]:
    start, end = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    count = max(2, int(np.ceil(np.linalg.norm(end - start) / _GUIDE_STEP_M)))
    u = np.linspace(0.0, 1.0, count, endpoint=False)[:, None]
    return start + u * (end - start), np.tile(np.asarray(normal, dtype=np.float64), (count, 1))


def _turn(x0: float, x1: float, y: float, height: float, kind: str) -> tuple[Array, Array]:
    """Move between passes: along x at the arc's lowest view, or a half circle beyond the raster's end."""
    if kind == "arc":
        low = np.radians(ARC_MIN_ELEVATION_DEG)
        return _line((x0, y, height), (x1, y, height), (0.0, np.sign(y) * np.cos(low), np.sin(low)))
    radius = abs(x1 - x0) / 2
    count = max(2, int(np.ceil(np.pi * radius / _GUIDE_STEP_M)))
    angle = np.linspace(0.0, np.pi, count, endpoint=False)
    centre_x = (x0 + x1) / 2
    # From (x0, y) round to (x1, y), bulging away from the part (+y at the +y end).
    px = centre_x + (x0 - centre_x) * np.cos(angle)
    py = y + np.sign(y) * radius * np.sin(angle)
    bases = np.column_stack([px, py, np.full(count, height)])
    return bases, np.tile([0.0, 0.0, 1.0], (count, 1))


def _follow_surface(
    mesh: o3d.geometry.TriangleMesh, origins: Array, normals: Array, standoff_m: float
) -> tuple[Array, Array]:
    """Camera positions along each normal, ``standoff_m`` from the surface hit by the optical axis.

    No surface the ray bundle around the axis sees may come closer than :data:`MIN_RANGE_M`.
    """
    offsets = _footprint(normals)  # (N, K, 3); offset 0 is the optical axis itself
    starts = origins[:, None, :] + offsets
    directions = np.broadcast_to(-normals[:, None, :], starts.shape)
    rays = np.concatenate([starts, directions], axis=-1).reshape(-1, 6).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    hits = (
        scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"]
        .numpy()
        .reshape(len(origins), -1)
        .astype(np.float64)
    )
    advance = np.minimum(hits[:, 0] - standoff_m, hits.min(axis=1) - min(MIN_RANGE_M, standoff_m))
    seen = np.isfinite(advance)
    if not seen.any():
        raise ScriptedTrajectoryError("scan path: no ray hits the part; is the mesh empty?")
    # Where the whole bundle misses (beyond an edge), hold the neighbouring height instead of diving.
    index = np.arange(len(advance))
    advance = np.interp(index, index[seen], advance[seen])
    window = max(1, round(_CLEARANCE_WINDOW_M / _GUIDE_STEP_M))
    # Minimum first, so smoothing cannot pull the camera closer than the clearance to a rising edge.
    advance = gaussian_filter1d(
        minimum_filter1d(advance, window, mode="nearest"), _SMOOTH_SIGMA_M / _GUIDE_STEP_M, mode="nearest"
    )
    return origins - advance[:, None] * normals, normals


def _footprint(normals: Array) -> Array:
    """Ray offsets perpendicular to each normal: the axis plus two rings of eight."""
    side = np.cross(normals, [1.0, 0.0, 0.0])
    fallback = np.linalg.norm(side, axis=1) < 1e-6
    side[fallback] = np.cross(normals[fallback], [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    other = np.cross(normals, side)
    angle = 2 * np.pi * np.arange(8) / 8
    ring = [(r * np.cos(a), r * np.sin(a)) for r in _FOOTPRINT_RADII_M for a in angle]
    coeffs = np.array([(0.0, 0.0), *ring])
    return np.asarray(
        coeffs[None, :, :1] * side[:, None, :] + coeffs[None, :, 1:] * other[:, None, :], dtype=np.float64
    )


def _path_length(eyes: Array, normals: Array, standoff_m: float) -> Array:
    """Cumulative path length; turning counts as arc length at the standoff, so rotation is rate-limited."""
    move = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
    turn = np.arccos(np.clip(np.sum(normals[1:] * normals[:-1], axis=1), -1.0, 1.0)) * standoff_m
    step = np.maximum(np.maximum(move, turn), 1e-9)  # strictly increasing, for interpolation
    return np.concatenate([[0.0], np.cumsum(step)])


def _radial_hint(base_T_part: Array) -> Array:
    """Image up = away from the robot: keeps the wrist near its natural, unflipped pose."""
    radial = np.array([base_T_part[0, 3], base_T_part[1, 3], 0.0])
    norm = float(np.linalg.norm(radial))
    return radial / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])


def _solve_path(robot: RobotModel, base_T_cameras: Array, flange_T_camera: Array, label: str) -> Array:
    """IK for every camera pose, from the middle outwards, each seeded by its solved neighbour."""
    count = len(base_T_cameras)
    middle = count // 2
    out = np.empty((count, len(robot.joint_names)))
    out[middle] = _ik(robot, base_T_cameras[middle], flange_T_camera, _home(robot), middle, label)
    for order in (range(middle + 1, count), range(middle - 1, -1, -1)):
        for i in order:
            previous = out[i - 1] if i > middle else out[i + 1]
            out[i] = _ik(robot, base_T_cameras[i], flange_T_camera, previous, i, label)
            jump = np.abs(out[i] - previous)
            if jump.max() > _MAX_WAYPOINT_JUMP_RAD:
                joint = robot.joint_names[int(np.argmax(jump))]
                raise ScriptedTrajectoryError(
                    f"{label}: {joint} jumps {jump.max():.2f} rad at waypoint {i} of {count} "
                    "(IK changed branch)"
                )
    return out


def _ik(
    robot: RobotModel, base_T_camera: Array, flange_T_camera: Array, seed: Array, index: int, label: str
) -> Array:
    try:
        return camera_ik(robot, base_T_camera, flange_T_camera, seed)
    except IKError as exc:
        x, y, z = base_T_camera[:3, 3]
        raise ScriptedTrajectoryError(
            f"{label}: camera pose {index} at ({x:.3f}, {y:.3f}, {z:.3f}) m is out of reach ({exc})"
        ) from exc


def _time_law(length_m: float, speed_m_s: float, rate_hz: float) -> tuple[Array, Array]:
    """Sample times and path positions: constant speed with cosine speed ramps at both ends."""
    ramp = min(_RAMP_S, length_m / speed_m_s)
    duration = length_m / speed_m_s + ramp
    t = _grid(duration, rate_hz, ())

    def ramp_s(tau: Array) -> Array:
        return np.asarray(speed_m_s / 2 * (tau - ramp / np.pi * np.sin(np.pi * tau / ramp)), dtype=np.float64)

    s = speed_m_s * (t - ramp / 2)
    s = np.where(t < ramp, ramp_s(np.minimum(t, ramp)), s)
    s = np.where(t > duration - ramp, length_m - ramp_s(np.minimum(duration - t, ramp)), s)
    return t, np.clip(s, 0.0, length_m)


def _grid(duration: float, rate_hz: float, extra: Sequence[float]) -> Array:
    """Sample times ``k / rate_hz`` plus 0, ``duration`` and ``extra``, strictly increasing.

    A grid time within 1 us of a required time is dropped, so no two samples nearly coincide.
    """
    required = np.unique(np.concatenate([[0.0, duration], np.asarray(extra, dtype=np.float64)]))
    uniform = np.arange(int(np.floor(duration * rate_hz)) + 1) / rate_hz
    gap = np.min(np.abs(uniform[:, None] - required[None, :]), axis=1)
    return np.sort(np.concatenate([required, uniform[gap > 1e-6]]))


def _check_limits(robot: RobotModel, trajectory: JointTrajectory, label: str) -> None:
    limits = robot.limits
    q, t = trajectory.positions, trajectory.t_s
    velocity = np.abs(np.diff(q, axis=0) / np.diff(t)[:, None])
    for j, name in enumerate(robot.joint_names):
        limit = limits[name]
        low, high = float(q[:, j].min()), float(q[:, j].max())
        if low < limit.lower - 1e-9 or high > limit.upper + 1e-9:
            raise ScriptedTrajectoryError(
                f"{label}: {name} spans [{low:.3f}, {high:.3f}] rad, outside its limits "
                f"[{limit.lower:.3f}, {limit.upper:.3f}]"
            )
        k = int(np.argmax(velocity[:, j]))
        if velocity[k, j] > limit.velocity:
            raise ScriptedTrajectoryError(
                f"{label}: {name} moves at {velocity[k, j]:.2f} rad/s at t = {t[k]:.2f} s, "
                f"above its limit {limit.velocity:.2f} rad/s"
            )


# --------------------------------------------------------------------------------------------------
# Calibration trajectory


def calibration_trajectory(
    *,
    robot: RobotModel | None = None,
    flange_T_camera: npt.ArrayLike = DEFAULT_FLANGE_T_CAMERA,
    table_z_m: float = 0.0,
    centre_xy: tuple[float, float] = (1.1, 0.0),
    standoff_m: float = 0.38,
    tilts_deg: Sequence[float] = (-25.0, 0.0, 25.0),
    standoffs_m: Sequence[float] | None = None,
    dwell_s: float = 1.0,
    move_s: float = 2.0,
    rate_hz: float = 30.0,
) -> tuple[JointTrajectory, list[tuple[float, float]]]:
    """Stops looking at the table from a grid of tilts about two axes, for hand-eye calibration.

    Stop (a, b) has the camera rotated by a about its x axis, then b about its (new) y axis, from looking
    straight down (image up pointing away from the robot); its optical axis meets the table at
    ``centre_xy`` after ``standoff_m``. The grid is visited row by row in a serpentine order.

    Args:
        robot: The robot model; the built-in ABB IRB 2600 when None.
        flange_T_camera: (4, 4) hand-eye transform tool0 -> optical frame.
        table_z_m: Height of the table top in the base frame (m).
        centre_xy: Point on the table every stop looks at (m, base frame).
        standoff_m: Distance along the optical axis from the camera to that point (m).
        tilts_deg: Tilt angles about each camera axis; the stops are their full grid.
        standoffs_m: When given, stop k uses ``standoffs_m[k % len(standoffs_m)]`` instead of
            ``standoff_m``: stops at two distances separate a depth-scale error from the hand-eye's
            translation along the optical axis.
        dwell_s: Time at rest at each stop.
        move_s: Time of each move between stops.
        rate_hz: Sample rate.

    Returns:
        The trajectory, and the ``(start, end)`` times (s) of each stop, in visiting order.

    Raises:
        ScriptedTrajectoryError: A stop is out of reach, or a joint or velocity limit is violated.
    """
    if not tilts_deg:
        raise ScriptedTrajectoryError(
            "calibration_trajectory: dwell, move, rate must be positive and tilts non-empty"
        )
    distances = list(standoffs_m) if standoffs_m else [standoff_m]
    stops = [(a, b, distances[k % len(distances)]) for k, (a, b) in enumerate(_serpentine(tilts_deg))]
    return calibration_stops_trajectory(
        stops,
        robot=robot,
        flange_T_camera=flange_T_camera,
        table_z_m=table_z_m,
        centre_xy=centre_xy,
        dwell_s=dwell_s,
        move_s=move_s,
        rate_hz=rate_hz,
    )


def calibration_stops_trajectory(
    stops: Sequence[tuple[float, float, float]],
    *,
    robot: RobotModel | None = None,
    flange_T_camera: npt.ArrayLike = DEFAULT_FLANGE_T_CAMERA,
    table_z_m: float = 0.0,
    centre_xy: tuple[float, float] = (1.1, 0.0),
    dwell_s: float = 1.0,
    move_s: float = 2.0,
    rate_hz: float = 30.0,
) -> tuple[JointTrajectory, list[tuple[float, float]]]:
    """Stops at given tilts and distances, visited in order (see :func:`calibration_trajectory`).

    Args:
        stops: Per stop (tilt about camera x deg, tilt about camera y deg, standoff m).
        robot: The robot model; the built-in ABB IRB 2600 when None.
        flange_T_camera: (4, 4) hand-eye transform tool0 -> optical frame.
        table_z_m: Height of the table top in the base frame (m).
        centre_xy: Point on the table every stop looks at (m, base frame).
        dwell_s: Time at rest at each stop.
        move_s: Time of each move between stops.
        rate_hz: Sample rate.

    Returns:
        The trajectory, and the ``(start, end)`` times (s) of each stop.

    Raises:
        ScriptedTrajectoryError: A stop is out of reach, or a joint or velocity limit is violated.
    """
    robot = robot or _builtin_robot()
    label = "calibration_trajectory"
    if dwell_s <= 0 or move_s <= 0 or rate_hz <= 0 or not stops:
        raise ScriptedTrajectoryError(f"{label}: dwell, move, rate must be positive and stops non-empty")
    centre = np.array([centre_xy[0], centre_xy[1], table_z_m])
    hand_eye = np.asarray(flange_T_camera, dtype=np.float64)
    joints = [_home(robot)]
    for i, (a, b, standoff) in enumerate(stops):
        joints.append(_ik(robot, tilted_camera(centre, standoff, a, b), hand_eye, joints[-1], i, label))
    trajectory, windows = _stop_and_go(robot, np.array(joints[1:]), dwell_s, move_s, rate_hz)
    _check_limits(robot, trajectory, label)
    return trajectory, windows


def _serpentine(tilts_deg: Sequence[float]) -> list[tuple[float, float]]:
    rows = [[(a, b) for b in (tilts_deg if i % 2 == 0 else tilts_deg[::-1])] for i, a in enumerate(tilts_deg)]
    return [(float(a), float(b)) for row in rows for a, b in row]


def tilted_camera(centre: Array, standoff_m: float, about_x_deg: float, about_y_deg: float) -> Array:
    """Camera pose looking at ``centre`` from ``standoff_m``, tilted about its x then its y axis.

    Untilted, it looks straight down with image up pointing away from the robot.
    """
    eye = centre + np.array([0.0, 0.0, standoff_m])
    down = look_at(eye, centre, _radial_hint(pose((centre[0], centre[1], centre[2]), (0.0, 0.0, 0.0))))
    tilt = Rotation.from_euler("XY", [about_x_deg, about_y_deg], degrees=True).as_matrix()
    out = np.eye(4)
    out[:3, :3] = down[:3, :3] @ tilt
    out[:3, 3] = centre - standoff_m * out[:3, 2]
    return out


def _stop_and_go(
    robot: RobotModel, stops: Array, dwell_s: float, move_s: float, rate_hz: float
) -> tuple[JointTrajectory, list[tuple[float, float]]]:
    period = dwell_s + move_s
    windows = [(i * period, i * period + dwell_s) for i in range(len(stops))]
    duration = windows[-1][1]
    t = _grid(duration, rate_hz, [edge for window in windows for edge in window])
    index = np.minimum((t // period).astype(int), len(stops) - 1)
    phase = np.clip((t - index * period - dwell_s) / move_s, 0.0, 1.0)
    blend = (1 - np.cos(np.pi * phase)) / 2  # zero velocity at both ends of a move
    following = stops[np.minimum(index + 1, len(stops) - 1)]
    positions = stops[index] + blend[:, None] * (following - stops[index])
    return JointTrajectory(robot.joint_names, t, positions), windows
