"""Numerical inverse kinematics of a :class:`~cellscan.recordings.models.robot.RobotModel`, and camera aiming.

:func:`solve_ik` finds joint positions whose ``base_T_flange`` matches a target, by bounded nonlinear least
squares (``scipy.optimize.least_squares``, trust-region reflective) on the position error and the rotation
vector of the orientation error, with the analytic Jacobian from pinocchio. The caller's seed is tried first
(so a path solved waypoint by waypoint stays on one branch); deterministic restarts follow only if it fails.
:func:`camera_ik` does the same for a camera pose through a hand-eye ``flange_T_camera``, and :func:`look_at`
builds a camera pose (optical frame: z forward, x right, y down) aimed at a point.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio
from scipy.optimize import least_squares

from cellscan.recordings.models.errors import IKError
from cellscan.recordings.models.robot import RobotModel

Array = npt.NDArray[np.float64]

RESTARTS = 24
"""Deterministic random seeds tried after the caller's seed fails."""

# Wrist joints of an industrial arm often allow +-400 deg; restarts sample one turn only, because every
# solution repeats every 2 pi and the caller's seed decides which turn a path uses.
_RESTART_HALF_RANGE = np.pi
_BOUND_MARGIN = 1e-9  # least_squares ('trf') needs a start strictly inside the bounds


@dataclass(frozen=True)
class _Chain:
    """A private pinocchio copy of the robot, so Jacobians do not touch the model's own data."""

    model: Any
    data: Any
    flange_id: int
    base_R_world: Array
    base_p_world: Array
    lower: Array
    upper: Array


_CHAINS: weakref.WeakKeyDictionary[RobotModel, _Chain] = weakref.WeakKeyDictionary()


def _chain(robot: RobotModel) -> _Chain:
    chain = _CHAINS.get(robot)
    if chain is None:
        chain = _build_chain(robot)
        _CHAINS[robot] = chain
    return chain


def _build_chain(robot: RobotModel) -> _Chain:
    model = pinocchio.buildModelFromXML(robot.urdf_text)
    data = model.createData()
    base_id = int(model.getFrameId(robot.base_frame))
    if int(model.frames[base_id].parentJoint) != 0:
        raise IKError(
            f"{robot.source}: base frame {robot.base_frame!r} moves with a joint; IK needs a fixed base"
        )
    pinocchio.framesForwardKinematics(model, data, pinocchio.neutral(model))
    world_M_base = data.oMf[base_id]
    limits = robot.limits
    return _Chain(
        model=model,
        data=data,
        flange_id=int(model.getFrameId(robot.flange_frame)),
        base_R_world=np.array(world_M_base.rotation, dtype=np.float64).T,
        base_p_world=np.array(world_M_base.translation, dtype=np.float64),
        lower=np.array([limits[j].lower for j in robot.joint_names], dtype=np.float64),
        upper=np.array([limits[j].upper for j in robot.joint_names], dtype=np.float64),
    )


def _flange_pose(chain: _Chain, q: Array) -> tuple[Array, Array]:
    """Return (base_R_flange, base_p_flange) and leave the joint Jacobians in ``chain.data``."""
    pinocchio.computeJointJacobians(chain.model, chain.data, q)
    world_M_flange = pinocchio.updateFramePlacement(chain.model, chain.data, chain.flange_id)
    rotation = chain.base_R_world @ np.asarray(world_M_flange.rotation)
    position = chain.base_R_world @ (np.asarray(world_M_flange.translation) - chain.base_p_world)
    return rotation, position


class _Problem:
    """Residual and Jacobian of ``base_T_flange(q) - target`` for least_squares."""

    def __init__(self, chain: _Chain, base_T_target: Array) -> None:
        self.chain = chain
        self.target_R = base_T_target[:3, :3]
        self.target_p = base_T_target[:3, 3]

    def residual(self, q: Array) -> Array:
        rotation, position = _flange_pose(self.chain, q)
        error_R = self.target_R.T @ rotation
        return np.concatenate([position - self.target_p, np.asarray(pinocchio.log3(error_R))])

    def jacobian(self, q: Array) -> Array:
        chain = self.chain
        rotation, _ = _flange_pose(chain, q)
        world_J = np.asarray(
            pinocchio.getFrameJacobian(
                chain.model, chain.data, chain.flange_id, pinocchio.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )
        )
        linear, angular = chain.base_R_world @ world_J[:3], chain.base_R_world @ world_J[3:]
        # d log3(target_R^T R) = Jlog3 * (body angular velocity R^T omega): exact, not only near the solution.
        error_R = self.target_R.T @ rotation
        rot = np.asarray(pinocchio.Jlog3(error_R)) @ rotation.T @ angular
        return np.vstack([linear, rot])


def _errors(residual: Array) -> tuple[float, float]:
    return float(np.linalg.norm(residual[:3])), float(np.linalg.norm(residual[3:]))


def _solve_from(problem: _Problem, seed: Array) -> tuple[Array, float, float]:
    chain = problem.chain
    start = np.clip(seed, chain.lower + _BOUND_MARGIN, chain.upper - _BOUND_MARGIN)
    result = least_squares(
        problem.residual,
        start,
        jac=problem.jacobian,
        bounds=(chain.lower, chain.upper),
        method="trf",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
        max_nfev=100,
    )
    q = np.asarray(result.x, dtype=np.float64)
    pos, rot = _errors(problem.residual(q))
    return q, pos, rot


def _restart_seeds(chain: _Chain, count: int) -> Array:
    rng = np.random.default_rng(0)  # fixed: the same target always gets the same answer
    lower = np.maximum(chain.lower, -_RESTART_HALF_RANGE)
    upper = np.minimum(chain.upper, _RESTART_HALF_RANGE)
    return np.asarray(rng.uniform(lower, upper, size=(count, len(lower))), dtype=np.float64)


def solve_ik(
    robot: RobotModel,
    base_T_flange: npt.ArrayLike,
    seed: npt.ArrayLike,
    *,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-6,
) -> Array:
    """Joint positions whose flange pose is ``base_T_flange``, as close to ``seed``'s branch as possible.

    Args:
        robot: The robot model.
        base_T_flange: (4, 4) target pose of the flange frame in the base frame.
        seed: (J,) starting joint positions in ``robot.joint_names`` order (rad); tried first.
        tol_m: Largest accepted position error (m).
        tol_rad: Largest accepted orientation error (rad).

    Returns:
        (J,) joint positions within the joint limits.

    Raises:
        IKError: No start (the seed, then :data:`RESTARTS` fixed random ones) converges within tolerance.
        ValueError: The target or seed has the wrong shape.
    """
    target = np.asarray(base_T_flange, dtype=np.float64)
    start = np.asarray(seed, dtype=np.float64)
    n = len(robot.joint_names)
    if target.shape != (4, 4) or start.shape != (n,):
        raise ValueError(
            f"solve_ik expects a (4, 4) target and a ({n},) seed, got {target.shape}, {start.shape}"
        )
    chain = _chain(robot)
    problem = _Problem(chain, target)
    best = (np.inf, np.inf)
    for attempt in (start, *_restart_seeds(chain, RESTARTS)):
        q, pos, rot = _solve_from(problem, attempt)
        if pos <= tol_m and rot <= tol_rad:
            return q
        best = min(best, (pos, rot))
    x, y, z = target[:3, 3]
    raise IKError(
        f"IK: no joint solution reaches base_T_flange at ({x:.3f}, {y:.3f}, {z:.3f}) m; "
        f"best residual {best[0]:.3g} m, {best[1]:.3g} rad after {RESTARTS + 1} starts"
    )


def camera_ik(
    robot: RobotModel,
    base_T_camera_target: npt.ArrayLike,
    flange_T_camera: npt.ArrayLike,
    seed: npt.ArrayLike,
    *,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-6,
) -> Array:
    """Joint positions that put a flange-mounted camera at ``base_T_camera_target``.

    Args:
        robot: The robot model.
        base_T_camera_target: (4, 4) wanted camera pose in the base frame.
        flange_T_camera: (4, 4) hand-eye transform of the camera on the flange.
        seed: (J,) starting joint positions (rad).
        tol_m: Largest accepted position error of the flange (m).
        tol_rad: Largest accepted orientation error (rad).

    Returns:
        (J,) joint positions.

    Raises:
        IKError: The camera pose is out of reach.
    """
    base_T_flange = np.asarray(base_T_camera_target, dtype=np.float64) @ np.linalg.inv(
        np.asarray(flange_T_camera, dtype=np.float64)
    )
    return solve_ik(robot, base_T_flange, seed, tol_m=tol_m, tol_rad=tol_rad)


def look_at(eye: npt.ArrayLike, target: npt.ArrayLike, up_hint: npt.ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    """Pose of an optical frame (z forward, x right, y down) at ``eye`` looking at ``target``.

    The image's up direction (-y) is ``up_hint`` projected onto the image plane. When the view is parallel
    to ``up_hint`` the world axis least aligned with the view is used instead, so the result is always valid.

    Args:
        eye: (3,) camera position (m).
        target: (3,) point the optical axis passes through (m).
        up_hint: (3,) direction that should appear up in the image.

    Returns:
        (4, 4) ``base_T_camera``.

    Raises:
        ValueError: ``eye`` and ``target`` coincide.
    """
    eye_p = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye_p
    distance = float(np.linalg.norm(forward))
    if distance < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z = forward / distance
    up = np.asarray(up_hint, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6 * max(float(np.linalg.norm(up)), 1e-300):
        x = np.cross(z, np.eye(3)[int(np.argmin(np.abs(z)))])
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, np.cross(z, x), z, eye_p
    return out
