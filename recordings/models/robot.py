"""Robot model (URDF) and forward kinematics through pinocchio.

The model answers two questions ingest needs: which joints a recording must carry, in which order, and
where the flange (tool0) is in the base frame for a given joint vector. Everything pinocchio raises is
turned into :class:`~cellscan.recordings.errors.RobotModelError` with a one-line message naming the source.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio

from cellscan.recordings.models.errors import RobotModelError
from cellscan.recordings.models.native import native_stderr

BUILTIN_URDF: Path = Path(__file__).parents[1] / "data" / "abb_irb2600_12_165.urdf"
"""URDF of the ABB IRB 2600-12/1.65 (kinematics of ROS-Industrial abb_irb2600_support, no meshes)."""

BUILTIN_SOURCE = "built-in ABB IRB 2600-12/1.65"

# Pinocchio joint models with exactly one position and one velocity coordinate. Continuous joints become
# RUBX/RUBY/RUBZ (cos/sin, nq=2) and are rejected, because recordings carry a single angle per joint.
_ONE_DOF_JOINTS = frozenset(
    {
        "JointModelRX",
        "JointModelRY",
        "JointModelRZ",
        "JointModelRevoluteUnaligned",
        "JointModelPX",
        "JointModelPY",
        "JointModelPZ",
        "JointModelPrismaticUnaligned",
    }
)


@dataclass(frozen=True)
class JointLimit:
    """Position and velocity limits of one actuated joint.

    Attributes:
        lower: Lowest position (rad or m).
        upper: Highest position (rad or m).
        velocity: Largest absolute velocity (rad/s or m/s).
    """

    lower: float
    upper: float
    velocity: float


class RobotModel:
    """A serial robot loaded from URDF, with forward kinematics from ``base_frame`` to ``flange_frame``.

    Build it with :meth:`from_urdf_string`, :meth:`from_urdf_file` or :meth:`builtin`.
    """

    def __init__(
        self, model: Any, *, urdf_text: str, flange_frame: str, base_frame: str, source: str
    ) -> None:
        """Wrap an already-built pinocchio model; prefer the classmethod constructors.

        Args:
            model: The ``pinocchio.Model``.
            urdf_text: The URDF the model was built from.
            flange_frame: Name of the frame whose pose :meth:`fk` returns.
            base_frame: Name of the frame :meth:`fk` expresses poses in.
            source: Human-readable origin of the model, used in error messages.

        Raises:
            RobotModelError: A frame is missing or a joint is not a 1-DoF revolute/prismatic joint.
        """
        self._model = model
        self._urdf_text = urdf_text
        self._source = source
        self._flange_frame = flange_frame
        self._base_frame = base_frame
        self._flange_id = self._frame_id(flange_frame, "flange")
        self._base_id = self._frame_id(base_frame, "base")
        self._joint_names, self._limits = self._actuated_joints()
        # One Data reused by every fk call: allocating it is the expensive part of a small FK.
        self._data = model.createData()

    # ----------------------------------------------------------------------------------------------
    # Construction

    @classmethod
    def from_urdf_string(
        cls,
        text: str,
        *,
        flange_frame: str = "tool0",
        base_frame: str = "base_link",
        source: str = "<string>",
    ) -> RobotModel:
        """Build a model from URDF text.

        Args:
            text: The URDF XML.
            flange_frame: Frame whose pose :meth:`fk` returns (a link or joint name).
            base_frame: Frame :meth:`fk` expresses poses in.
            source: Human-readable origin of ``text`` (file path, ``/robot_description``, ...).

        Returns:
            The robot model.

        Raises:
            RobotModelError: The URDF is invalid, a frame is missing, or a joint is unsupported.
        """
        with native_stderr() as parser_said:
            try:
                model = pinocchio.buildModelFromXML(text)
            except Exception as exc:  # pinocchio raises ValueError/RuntimeError; never let them escape raw.
                failed: Exception | None = exc
            else:
                failed = None
        if failed is not None:
            # urdfdom names the cause on stderr ("Error:   Joint [j] ... does not specify limits").
            said = [
                line.removeprefix("Error:").strip() for line in parser_said() if line.startswith("Error:")
            ]
            detail = said[0] if said else str(failed).strip().splitlines()[0] or type(failed).__name__
            raise RobotModelError(f"{source}: not a valid URDF robot model ({detail})") from failed
        return cls(model, urdf_text=text, flange_frame=flange_frame, base_frame=base_frame, source=source)

    @classmethod
    def from_urdf_file(
        cls,
        path: Path,
        *,
        flange_frame: str = "tool0",
        base_frame: str = "base_link",
        source: str | None = None,
    ) -> RobotModel:
        """Build a model from a URDF file.

        Args:
            path: The URDF file.
            flange_frame: Frame whose pose :meth:`fk` returns.
            base_frame: Frame :meth:`fk` expresses poses in.
            source: Human-readable origin; defaults to the file path.

        Returns:
            The robot model.

        Raises:
            RobotModelError: The file cannot be read or does not hold a usable URDF.
        """
        label = str(path) if source is None else source
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise RobotModelError(f"{label}: cannot read URDF file ({exc})") from exc
        return cls.from_urdf_string(text, flange_frame=flange_frame, base_frame=base_frame, source=label)

    @classmethod
    def builtin(cls) -> RobotModel:
        """Return the built-in ABB IRB 2600-12/1.65 model (base_link to tool0).

        Returns:
            The robot model.
        """
        return cls.from_urdf_file(BUILTIN_URDF, source=BUILTIN_SOURCE)

    # ----------------------------------------------------------------------------------------------
    # Properties

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Actuated joints in model order; the order :meth:`fk` expects."""
        return self._joint_names

    @property
    def limits(self) -> dict[str, JointLimit]:
        """Limits per actuated joint name (a fresh dict each time)."""
        return dict(self._limits)

    @property
    def flange_frame(self) -> str:
        """Name of the frame whose pose :meth:`fk` returns."""
        return self._flange_frame

    @property
    def base_frame(self) -> str:
        """Name of the frame :meth:`fk` expresses poses in."""
        return self._base_frame

    @property
    def source(self) -> str:
        """Human-readable origin of the model (file path, ``/robot_description``, built-in)."""
        return self._source

    @property
    def urdf_text(self) -> str:
        """The URDF XML the model was built from."""
        return self._urdf_text

    # ----------------------------------------------------------------------------------------------
    # Kinematics

    def fk(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Pose of the flange frame in the base frame.

        Args:
            q: Joint positions in :attr:`joint_names` order (rad or m), shape ``(n,)`` or ``(N, n)``.

        Returns:
            ``base_T_flange`` as a ``(4, 4)`` or ``(N, 4, 4)`` homogeneous float64 matrix.

        Raises:
            ValueError: ``q`` does not have ``n`` columns.
        """
        qs = np.asarray(q, dtype=np.float64)
        n = len(self._joint_names)
        if qs.ndim not in (1, 2) or qs.shape[-1] != n:
            raise ValueError(f"fk expects joint positions of shape ({n},) or (N, {n}), got {qs.shape}")
        rows = np.ascontiguousarray(qs.reshape(-1, n))
        out = np.empty((rows.shape[0], 4, 4), dtype=np.float64)
        for i, row in enumerate(rows):
            out[i] = self._fk_row(row)
        return out[0] if qs.ndim == 1 else out

    def _fk_row(self, q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        # Joint placements once, then only the two frames needed (cheaper than framesForwardKinematics).
        pinocchio.forwardKinematics(self._model, self._data, q)
        o_m_flange = pinocchio.updateFramePlacement(self._model, self._data, self._flange_id)
        o_m_base = pinocchio.updateFramePlacement(self._model, self._data, self._base_id)
        return np.array(o_m_base.actInv(o_m_flange).homogeneous, dtype=np.float64)

    # ----------------------------------------------------------------------------------------------
    # Joint-name matching

    def order_joints(self, names: Sequence[str], *, source: str) -> npt.NDArray[np.intp]:
        """Indices that reorder a recording's joint vector into :attr:`joint_names` order.

        Exact names win; otherwise one common prefix (e.g. ``robot1_``) in front of every model joint
        name is accepted. Extra recorded names are ignored.

        Args:
            names: The recording's joint names (e.g. ``sensor_msgs/JointState.name``).
            source: Where the names come from (file and topic), for the error message.

        Returns:
            ``idx`` such that ``positions[idx]`` is in model order.

        Raises:
            RobotModelError: A model joint is missing, or the prefix match is ambiguous.
        """
        recorded = list(names)
        index = self._first_index(recorded)
        if all(j in index for j in self._joint_names):
            return np.array([index[j] for j in self._joint_names], dtype=np.intp)
        prefixes = self._matching_prefixes(index)
        if len(prefixes) == 1:
            p = prefixes[0]
            return np.array([index[p + j] for j in self._joint_names], dtype=np.intp)
        expects = f"which expects {list(self._joint_names)}"
        head = f"{source}: joint names {recorded} do not match the robot model ({self._source}) {expects}"
        if prefixes:
            raise RobotModelError(f"{head}; ambiguous prefixes: {prefixes}")
        missing = [j for j in self._joint_names if j not in index]
        raise RobotModelError(f"{head}; missing: {missing}")

    @staticmethod
    def _first_index(names: list[str]) -> dict[str, int]:
        index: dict[str, int] = {}
        for i, name in enumerate(names):
            index.setdefault(name, i)
        return index

    def _matching_prefixes(self, index: dict[str, int]) -> list[str]:
        if not self._joint_names:
            return []
        first = self._joint_names[0]
        candidates = sorted({n[: -len(first)] for n in index if n.endswith(first) and n != first})
        return [p for p in candidates if all(p + j in index for j in self._joint_names)]

    # ----------------------------------------------------------------------------------------------
    # Helpers used while building

    def _frame_id(self, name: str, role: str) -> int:
        if not self._model.existFrame(name):
            available = [f.name for f in self._model.frames if f.name != "universe"]
            raise RobotModelError(
                f"{self._source}: {role} frame {name!r} not found in the robot model; "
                f"available frames: {available}"
            )
        return int(self._model.getFrameId(name))

    def _actuated_joints(self) -> tuple[tuple[str, ...], dict[str, JointLimit]]:
        model = self._model
        names: list[str] = []
        limits: dict[str, JointLimit] = {}
        # Index 0 is pinocchio's 'universe' joint, not a robot joint.
        for joint_id in range(1, model.njoints):
            joint = model.joints[joint_id]
            name = str(model.names[joint_id])
            kind = str(joint.shortname())
            if kind not in _ONE_DOF_JOINTS:
                raise RobotModelError(
                    f"{self._source}: joint {name!r} is {kind} (nq={joint.nq}); only 1-DoF revolute or "
                    "prismatic joints are supported"
                )
            names.append(name)
            limits[name] = JointLimit(
                lower=float(model.lowerPositionLimit[joint.idx_q]),
                upper=float(model.upperPositionLimit[joint.idx_q]),
                velocity=float(model.velocityLimit[joint.idx_v]),
            )
        return tuple(names), limits
