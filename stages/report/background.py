"""Separating the part's points from the fixture's and table's before any statistic.

A scan of a part on a table holds table points within the comparison distance of the part's lower
edges; compared with the part they read as millimetre deviations. Two rules take them out: points
outside a box (the reference's bounding box grown by the comparison distance, or the user's crop box)
and points on or under the support plane, the plane found by RANSAC near the reference's lowest face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUPPORT_SEARCH_MARGIN = 0.25
"""The support plane is searched for in the reference's footprint grown by this share of its size: the
table around the part then outnumbers the bottom band of any one wall."""
SUPPORT_MAX_TILT_DEG = 25.0
"""A support plane tilted more than this from the base frame's xy plane is a wall, not a support."""
SUPPORT_MIN_POINTS = 50
RANSAC_SEED = 0
RANSAC_ITERATIONS = 1000
RANSAC_BATCH = 50  # planes scored at once: (50, N) distances stay small
REFITS = 20


@dataclass(frozen=True)
class SupportPlane:
    """A plane ``normal . p + offset = 0`` with the normal pointing to the part's side (base frame)."""

    normal: np.ndarray
    offset: float
    inliers: int

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) of each point to the plane, positive on the part's side."""
        return np.asarray(points @ self.normal + self.offset)


@dataclass(frozen=True)
class Background:
    """Which points are background, and why.

    Attributes:
        outside_box: Points outside the box (reference box grown by the comparison distance, or the crop).
        support: Points on the support plane (closer to it than to the part) or under it.
        plane: The support plane found, or None.
        box: The box used, ``(min, max)`` corners in the base frame (m).
    """

    outside_box: np.ndarray
    support: np.ndarray
    plane: SupportPlane | None
    box: tuple[np.ndarray, np.ndarray]

    @property
    def mask(self) -> np.ndarray:
        """Points that are background for either reason."""
        return np.asarray(self.outside_box | self.support)


def reference_box(vertices: np.ndarray, grow_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned box (base frame) of the reference's points grown by ``grow_m`` on every side."""
    return vertices.min(axis=0) - grow_m, vertices.max(axis=0) + grow_m


def inside(points: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Mask of the points inside the box (faces included)."""
    return np.asarray(np.all((points >= box[0]) & (points <= box[1]), axis=1))


def find_support_plane(
    points: np.ndarray, vertices: np.ndarray, band_m: float, threshold_m: float
) -> SupportPlane | None:
    """RANSAC plane among the points near the reference's lowest face.

    Candidates lie within ``band_m`` of the reference's lowest z and inside its footprint grown by
    :data:`SUPPORT_SEARCH_MARGIN`. The plane must hold :data:`SUPPORT_MIN_POINTS` inliers and be tilted
    at most :data:`SUPPORT_MAX_TILT_DEG`; otherwise there is no support plane (a part held in the air,
    or a crop that left the table out).
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    margin = SUPPORT_SEARCH_MARGIN * float(np.max(hi[:2] - lo[:2]))
    near = (
        (np.abs(points[:, 2] - lo[2]) <= band_m)
        & np.all(points[:, :2] >= lo[:2] - margin, axis=1)
        & np.all(points[:, :2] <= hi[:2] + margin, axis=1)
    )
    if near.sum() < SUPPORT_MIN_POINTS:
        return None
    candidates = points[near]
    inliers = _ransac(candidates, threshold_m)
    for _ in range(REFITS):  # least squares on the inliers: RANSAC's plane runs through three samples
        centroid = candidates[inliers].mean(axis=0)
        normal = np.linalg.svd(candidates[inliers] - centroid, full_matrices=False)[2][2]
        normal = normal if normal[2] >= 0 else -normal
        offset = -float(normal @ centroid)
        again = np.abs(candidates @ normal + offset) <= threshold_m
        if np.array_equal(again, inliers) or again.sum() < SUPPORT_MIN_POINTS:
            break
        inliers = again
    count = int(inliers.sum())
    if count < SUPPORT_MIN_POINTS or abs(normal[2]) < np.cos(np.radians(SUPPORT_MAX_TILT_DEG)):
        return None
    centre = vertices.mean(axis=0)
    if centre @ normal + offset < 0:  # the normal points to the part
        normal, offset = -normal, -offset
    return SupportPlane(normal, offset, count)


def _ransac(points: np.ndarray, threshold_m: float) -> np.ndarray:
    """Inlier mask of the plane through three of the points that holds the most within ``threshold_m``.

    Open3D's ``segment_plane`` does this in parallel threads and returns a different plane from run to
    run on a sparse table (tilts up to a degree apart, measured); seeded numpy sampling gives the same
    plane for the same cloud, so the report's bytes stay the same.
    """
    rng = np.random.default_rng(RANSAC_SEED)
    best, best_count = np.zeros(len(points), dtype=bool), -1
    for _ in range(RANSAC_ITERATIONS // RANSAC_BATCH):
        triples = points[rng.integers(0, len(points), size=(RANSAC_BATCH, 3))]
        normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
        length = np.linalg.norm(normals, axis=1)
        ok = length > 1e-12
        normals, origins = normals[ok] / length[ok, None], triples[ok, 0]
        within = np.abs(points @ normals.T - np.einsum("ij,ij->i", origins, normals)) <= threshold_m
        counts = within.sum(axis=0)
        if len(counts) and counts.max() > best_count:
            k = int(np.argmax(counts))  # the first of equal counts
            best, best_count = within[:, k], int(counts[k])
    return best


def separate(
    points: np.ndarray,
    deviation: np.ndarray,
    vertices: np.ndarray,
    grow_m: float,
    threshold_m: float,
    crop: tuple[np.ndarray, np.ndarray] | None = None,
) -> Background:
    """Mark the points that belong to the support or lie outside the box.

    A point on the support plane (within ``threshold_m``) is background when it is closer to the plane
    than to the reference: the part's walls touch the plane, and their lowest points stay the part's.
    A point under the plane by more than ``threshold_m`` is background.

    Args:
        points: (N, 3) cloud, base frame (m).
        deviation: (N,) deviation of each point from the reference (m).
        vertices: The reference's points in the base frame (mesh vertices or cloud points).
        grow_m: How far the reference's box is grown (the comparison distance).
        threshold_m: RANSAC inlier distance of the support plane.
        crop: A box that replaces the reference's grown box.
    """
    box = crop if crop is not None else reference_box(vertices, grow_m)
    outside_box = ~inside(points, box)
    plane = find_support_plane(points, vertices, grow_m, threshold_m)
    support = np.zeros(len(points), dtype=bool)
    if plane is not None:
        s = plane.signed_distance(points)
        support = (s < -threshold_m) | ((np.abs(s) <= threshold_m) & (np.abs(s) < np.abs(deviation)))
    return Background(outside_box, support & ~outside_box, plane, box)
