"""Transform trees from ``tf2_msgs/TFMessage`` (static, and over time) and message/matrix conversions."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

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
    # one into a zero matrix. A huge or tiny one is scaled first; the rest are left exactly as they are.
    scale = float(np.abs(quat).max()) if np.isfinite(quat).all() else 0.0
    if not (np.isfinite(translation).all() and scale > 0):
        raise RecordingContentError(
            f"translation {translation.tolist()} and quaternion {quat.tolist()}; "
            "expected finite numbers and a non-zero quaternion"
        )
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(quat / scale if not 1e-150 < scale < 1e150 else quat).as_matrix()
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


@dataclass
class Edge:
    """One parent -> child transform of a tf tree, static or sampled over time.

    Attributes:
        parent: Parent frame.
        child: Child frame.
        static: From ``/tf_static`` (one constant transform) rather than ``/tf``.
        stamps: Sample stamps, ns, sorted, without repeats (a static edge has its one stamp).
        matrices: ``parent_T_child`` at each stamp, shape (n, 4, 4).
    """

    parent: str
    child: str
    static: bool
    stamps: np.ndarray
    matrices: np.ndarray

    @property
    def name(self) -> str:
        """``parent -> child``."""
        return f"{self.parent} -> {self.child}"

    def at(self, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolate ``parent_T_child`` at ``stamps``; never extrapolate.

        Translation is interpolated linearly and rotation by slerp between the bracketing samples; a
        static edge holds at every stamp.

        Returns:
            A mask of the stamps the edge covers and the transforms there, shape (len(stamps), 4, 4)
            (identity where not covered).
        """
        out = np.tile(np.eye(4), (len(stamps), 1, 1))
        if self.static:
            out[:] = self.matrices[0]
            return np.ones(len(stamps), dtype=bool), out
        inside = (stamps >= self.stamps[0]) & (stamps <= self.stamps[-1])
        if not inside.any():
            return inside, out
        if len(self.stamps) == 1:
            out[inside] = self.matrices[0]
            return inside, out
        # Offsets from the first sample keep float64 exact to the nanosecond over any recording length.
        ts = (self.stamps - self.stamps[0]).astype(np.float64)
        t = (stamps[inside] - self.stamps[0]).astype(np.float64)
        slerp = Slerp(ts, Rotation.from_matrix(self.matrices[:, :3, :3]))
        out[inside, :3, :3] = slerp(t).as_matrix()
        for axis in range(3):
            out[inside, axis, 3] = np.interp(t, ts, self.matrices[:, axis, 3])
        return inside, out


@dataclass
class _Samples:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    matrices: list[np.ndarray] = field(default_factory=list)


class TransformBuffer:
    """A tf tree over time: static edges from ``/tf_static``, sampled edges from ``/tf``."""

    def __init__(self) -> None:
        self._samples: dict[str, _Samples] = {}
        self._edges: dict[str, Edge] | None = None

    def add_message(self, msg: Any, *, static: bool, where: str) -> None:
        """Add every transform of a ``TFMessage``.

        Raises:
            RecordingContentError: A child frame is given a second parent, or is both static and dynamic.
        """
        self._edges = None
        for stamped in msg.transforms:
            parent = str(stamped.header.frame_id).lstrip("/")
            child = str(stamped.child_frame_id).lstrip("/")
            samples = self._samples.setdefault(child, _Samples(parent, static))
            if samples.parent != parent or samples.static != static:
                raise RecordingContentError(
                    f"{where}: frame {child} has parent {parent} ({'static' if static else 'dynamic'}) but "
                    f"earlier {samples.parent} ({'static' if samples.static else 'dynamic'}); expected one "
                    "parent per frame"
                )
            stamp = stamped.header.stamp
            samples.stamps.append(int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec))
            samples.matrices.append(transform_to_matrix(stamped.transform))

    @property
    def edges(self) -> dict[str, Edge]:
        """Each child frame's edge from its parent, by child name."""
        if self._edges is None:
            self._edges = {child: _edge(child, s) for child, s in sorted(self._samples.items())}
        return self._edges

    @property
    def frames(self) -> set[str]:
        """All frame names in the tree."""
        return set(self._samples) | {s.parent for s in self._samples.values()}

    def _up(self, frame: str) -> list[str]:
        """Frames from ``frame`` up to its root."""
        path = [frame]
        while path[-1] in self._samples:
            parent = self._samples[path[-1]].parent
            if parent in path:
                raise RecordingContentError(f"/tf: frames form a loop at {parent}")
            path.append(parent)
        return path

    def chain(self, parent: str, child: str) -> list[tuple[Edge, bool]]:
        """The edges from ``parent`` to ``child``, each with whether it is walked child to parent.

        Raises:
            RecordingContentError: The frames are not connected.
        """
        up_child, up_parent = self._up(child), self._up(parent)
        common = next((f for f in up_parent if f in up_child), None)
        if common is None:
            raise RecordingContentError(
                f"/tf: no chain from {parent} to {child}; frames present: {', '.join(sorted(self.frames))}"
            )
        inverted = [(self.edges[f], True) for f in up_parent[: up_parent.index(common)]]
        forward = [(self.edges[f], False) for f in reversed(up_child[: up_child.index(common)])]
        return inverted + forward

    def lookup(
        self, parent: str, child: str, stamps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
        """Return ``parent_T_child`` at each stamp, composed from each edge interpolated there.

        Returns:
            A mask of the stamps every edge of the chain covers, ``parent_T_child`` at those stamps, and
            by edge name the number of stamps that edge does not cover.

        Raises:
            RecordingContentError: The frames are not connected.
        """
        inside = np.ones(len(stamps), dtype=bool)
        result = np.tile(np.eye(4), (len(stamps), 1, 1))
        missing: dict[str, int] = {}
        for edge, inverted in self.chain(parent, child):
            covered, matrices = edge.at(stamps)
            if not covered.all():
                missing[edge.name] = int(np.count_nonzero(~covered))
            inside &= covered
            result = result @ (np.stack([invert(m) for m in matrices]) if inverted else matrices)
        return inside, result[inside], missing


def _edge(child: str, samples: _Samples) -> Edge:
    stamps = np.asarray(samples.stamps, dtype=np.int64)
    matrices = np.asarray(samples.matrices, dtype=np.float64).reshape(-1, 4, 4)
    if samples.static:
        # A re-published static transform replaces the earlier one, as tf2 does.
        return Edge(samples.parent, child, True, stamps[-1:], matrices[-1:])
    order = np.argsort(stamps, kind="stable")
    stamps, matrices = stamps[order], matrices[order]
    keep = np.ones(len(stamps), dtype=bool)
    keep[1:] = np.diff(stamps) > 0
    return Edge(samples.parent, child, False, stamps[keep], matrices[keep])
