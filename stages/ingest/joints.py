"""Joint-state samples: collection, ordering by stamp, and interpolation at frame stamps."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellscan.recordings.formats.stamps import stamp_ns
from cellscan.recordings.models.robot import RobotModel
from cellscan.stages.ingest.errors import IngestError


@dataclass
class JointSamples:
    """Joint states collected from a recording, as recorded (any joint order per message).

    Attributes:
        stamps: Sample stamps, ns (robot clock).
        names: Joint names of each sample.
        positions: Joint positions (rad) of each sample, in the order of its names.
        skipped: Counted skips by reason.
    """

    stamps: list[int] = field(default_factory=list)
    names: list[tuple[str, ...]] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)

    def add(self, msg: Any, log_time_ns: int, where: str) -> None:
        """Add one ``JointState`` message; samples with non-finite positions are counted and skipped."""
        names = tuple(str(n) for n in msg.name)
        position = np.asarray(msg.position, dtype=np.float64)
        if position.size != len(names):
            raise IngestError(
                f"{where}: JointState has {len(names)} names but {position.size} positions; expected one each"
            )
        if not np.all(np.isfinite(position)):
            self.skipped["non_finite"] = self.skipped.get("non_finite", 0) + 1
            return
        self.stamps.append(stamp_ns(msg, log_time_ns))
        self.names.append(names)
        self.positions.append(position)

    def table(self, robot: RobotModel, where: str) -> tuple[np.ndarray, np.ndarray]:
        """Return (stamps, positions in the model's joint order), sorted, duplicate stamps dropped.

        Samples logged out of stamp order are sorted (the stamps come from the controller, the log order
        from the recorder's queue) and counted as ``reordered``; repeated stamps keep the first sample.
        """
        index: dict[tuple[str, ...], np.ndarray] = {}
        rows = np.empty((len(self.stamps), len(robot.joint_names)))
        for i, (names, position) in enumerate(zip(self.names, self.positions, strict=True)):
            if names not in index:
                index[names] = robot.order_joints(names, source=where)
            rows[i] = position[index[names]]
        stamps = np.asarray(self.stamps, dtype=np.int64)
        out_of_order = int(np.count_nonzero(np.diff(stamps) < 0))
        if out_of_order:
            self.skipped["reordered"] = out_of_order
        order = np.argsort(stamps, kind="stable")
        stamps, rows = stamps[order], rows[order]
        keep = np.ones(len(stamps), dtype=bool)
        keep[1:] = np.diff(stamps) > 0
        if not keep.all():
            self.skipped["duplicate_stamp"] = int(np.count_nonzero(~keep))
        return stamps[keep], rows[keep]


def interpolate(stamps: np.ndarray, positions: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linearly interpolate joint positions at stamps ``at``; never extrapolate.

    Linear interpolation between the bracketing samples: at controller rates (>= 100 Hz) the chord error
    of a smooth joint motion is far below the robot's repeatability.

    Returns:
        A mask of the stamps inside [first sample, last sample] and the interpolated rows for those.
    """
    inside = (at >= stamps[0]) & (at <= stamps[-1]) if len(stamps) else np.zeros(len(at), dtype=bool)
    if len(stamps) == 0:
        return inside, np.zeros((0, positions.shape[1]))
    t = (at[inside] - stamps[0]).astype(np.float64)
    ts = (stamps - stamps[0]).astype(np.float64)
    rows = np.column_stack([np.interp(t, ts, positions[:, j]) for j in range(positions.shape[1])])
    return inside, rows.reshape(len(t), positions.shape[1])
