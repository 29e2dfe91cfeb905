"""Static transform trees from ``tf2_msgs/TFMessage`` and conversions between messages and matrices."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cellscan.recordings.formats.errors import RecordingContentError


def transform_to_matrix(transform: Any) -> np.ndarray:
    """Convert a ``geometry_msgs/Transform`` to a 4x4 homogeneous matrix.

    Raises:
        RecordingContentError: A non-finite number, or a zero quaternion (no rotation at all).
    """
    t, q = transform.translation, transform.rotation
    translation = np.array([t.x, t.y, t.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    # scipy raises on a zero quaternion, turns NaN into a NaN rotation and, its norm overflowing, a huge
    # one into a zero matrix: scaled by its largest component first, any finite non-zero one is a rotation.
    scale = float(np.abs(quat).max()) if np.isfinite(quat).all() else 0.0
    if not (np.isfinite(translation).all() and scale > 0):
        raise RecordingContentError(
            f"translation {translation.tolist()} and quaternion {quat.tolist()}; "
            "expected finite numbers and a non-zero quaternion"
        )
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(quat / scale).as_matrix()
    out[:3, 3] = translation
    return out


def invert(parent_T_child: np.ndarray) -> np.ndarray:
    """Invert a rigid 4x4 transform."""
    out = np.eye(4)
    rot = parent_T_child[:3, :3]
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ parent_T_child[:3, 3]
    return out


class TransformTree:
    """A tree of static transforms, each child with one parent (as tf requires)."""

    def __init__(self) -> None:
        self._parent: dict[str, tuple[str, np.ndarray]] = {}
        self._bad: dict[str, str] = {}

    def add_message(self, msg: Any) -> None:
        """Add every transform of a ``TFMessage``; a later transform of a child replaces an earlier.

        A transform that is no rigid motion (non-finite, zero quaternion) is kept as an error, raised by
        a :meth:`lookup` through it: a recording whose unused frames are broken still reads.
        """
        for stamped in msg.transforms:
            parent = str(stamped.header.frame_id).lstrip("/")
            child = str(stamped.child_frame_id).lstrip("/")
            try:
                self._parent[child] = (parent, transform_to_matrix(stamped.transform))
            except RecordingContentError as exc:
                self._parent[child] = (parent, np.eye(4))  # a placeholder: lookup raises instead
                self._bad[child] = f"/tf_static: {parent} -> {child} has {exc}"
            else:
                self._bad.pop(child, None)

    @property
    def frames(self) -> set[str]:
        """All frame names in the tree."""
        return set(self._parent) | {p for p, _ in self._parent.values()}

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
        """Return [(ancestor, ancestor_T_frame)] from the frame itself up to the root."""
        chain, seen = [(frame, np.eye(4))], {frame}
        while frame in self._parent:
            parent, parent_T_frame = self._parent[frame]
            if parent in seen:
                raise RecordingContentError(f"/tf_static: frames form a loop at {parent}")
            seen.add(parent)
            chain.append((parent, parent_T_frame @ chain[-1][1]))
            frame = parent
        return chain

    def lookup(self, parent: str, child: str) -> np.ndarray:
        """Return ``parent_T_child``.

        Raises:
            RecordingContentError: The frames are not connected, or a transform between them is broken.
        """
        up_child = dict(self._to_root(child))  # frame -> frame_T_child
        below_child = list(up_child)
        up_parent = self._to_root(parent)
        for i, (frame, frame_T_parent) in enumerate(up_parent):
            if frame in up_child:
                # The links used are those of the frames below the common one on either side.
                used = [f for f, _ in up_parent[:i]] + below_child[: below_child.index(frame)]
                if broken := [f for f in used if f in self._bad]:
                    raise RecordingContentError(self._bad[broken[0]])
                return np.asarray(invert(frame_T_parent) @ up_child[frame], dtype=np.float64)
        raise RecordingContentError(
            f"/tf_static: no chain from {parent} to {child}; frames present: {', '.join(sorted(self.frames))}"
        )
