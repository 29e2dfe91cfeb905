"""What inspection users read besides the statistics: check points and cross-sections.

Check points and section planes are given in the reference's own frame (the CAD file's, metres) and
placed in the robot base frame by the part pose, like the reference.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from cellscan.stages.report.errors import ReportError

CHECK_RADIUS_M = 0.002
"""A check point reads the median deviation of the measured points within this distance."""
SECTION_SLAB_M = 0.001
"""A section shows the measured points within this distance of its plane."""
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}

CheckPoint = tuple[str, float, float, float]
Plane = tuple[float, float, float, float, float, float]


def read_check_points(path: Path) -> tuple[CheckPoint, ...]:
    """Read ``name,x,y,z`` rows (metres, the reference's frame); ``#`` comments and a header are skipped.

    Raises:
        ReportError: A row without a name and three numbers, a repeated name, or no row at all.
    """
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot read the check points ({exc})") from exc
    rows: list[CheckPoint] = []
    for number, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if number == 1 and [c.strip().lower() for c in row] == ["name", "x", "y", "z"]:
            continue
        try:
            if len(row) != 4:
                raise ValueError
            x, y, z = (float(v) for v in row[1:])
        except ValueError:
            raise ReportError(
                f"{path}: line {number}: expected name,x,y,z (metres, the reference's frame), "
                f"got {','.join(row)!r}"
            ) from None
        name = row[0].strip()
        if not name or not all(math.isfinite(v) for v in (x, y, z)):
            raise ReportError(f"{path}: line {number}: a check point needs a name and finite x,y,z")
        if any(r[0] == name for r in rows):
            raise ReportError(f"{path}: line {number}: check point {name!r} is given twice")
        rows.append((name, x, y, z))
    if not rows:
        raise ReportError(f"{path}: no check point; expected rows of name,x,y,z (metres)")
    return tuple(rows)


def parse_plane(text: str, where: str) -> Plane:
    """Parse a section plane: ``x=V`` (``y=``, ``z=``: a plane across an axis) or ``x,y,z,nx,ny,nz``.

    Raises:
        ReportError: Neither form, or a zero normal.
    """
    text = text.strip()
    if "=" in text:
        axis, _, value = text.partition("=")
        try:
            offset = float(value)
        except ValueError:
            offset = math.nan
        if axis.strip().lower() not in AXES or not math.isfinite(offset):
            raise ReportError(f"{where}: {text!r}: expected x=V, y=V or z=V (metres)")
        normal = AXES[axis.strip().lower()]
        return (*(offset * c for c in normal), *normal)  # type: ignore[return-value]
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise ReportError(f"{where}: {text!r}: expected x=V, y=V, z=V or x,y,z,nx,ny,nz (metres)")
    if math.hypot(*values[3:]) < 1e-9:
        raise ReportError(f"{where}: {text!r}: the normal nx,ny,nz is zero")
    return tuple(values)  # type: ignore[return-value]


def check_point_readings(
    check_points: tuple[CheckPoint, ...],
    base_T_part: np.ndarray,
    points: np.ndarray,
    deviation: np.ndarray,
) -> list[dict[str, Any]]:
    """The deviation at each check point: the median over the measured points within the radius.

    Returns:
        Rows with ``name``, ``position_m`` (base frame), ``points`` and ``deviation_mm`` (None: no data).
    """
    tree = cKDTree(points) if len(points) else None
    rows = []
    for name, *xyz in check_points:
        position = base_T_part[:3, :3] @ np.asarray(xyz) + base_T_part[:3, 3]
        near = tree.query_ball_point(position, CHECK_RADIUS_M) if tree is not None else []
        value = float(np.median(deviation[near]) * 1e3) if len(near) else None
        rows.append(
            {"name": name, "position_m": position.tolist(), "points": len(near), "deviation_mm": value}
        )
    return rows


@dataclass(frozen=True)
class Section:
    """A cross-section: the nominal profile and the measured points near the plane, in plane coordinates.

    Attributes:
        label: The plane as given.
        origin: The plane's point, base frame (m).
        axes: (2, 3) the plane's right and up directions, base frame.
        nominal: (K, 2, 2) segments of the reference cut by the plane (m, plane coordinates).
        measured: (M, 2) the measured points within :data:`SECTION_SLAB_M` (m, plane coordinates).
        deviation: (M,) their deviations (m).
    """

    label: str
    origin: np.ndarray
    axes: np.ndarray
    nominal: np.ndarray
    measured: np.ndarray
    deviation: np.ndarray


def _plane_axes(normal: np.ndarray) -> np.ndarray:
    """Right and up in the plane: up is the base z (or y for a horizontal plane) projected on it."""
    for up in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
        v = np.asarray(up) - np.dot(up, normal) * normal
        if np.linalg.norm(v) > 0.1:
            v /= np.linalg.norm(v)
            return np.stack([np.cross(v, normal), v])
    raise AssertionError("unreachable: base z and y cannot both be parallel to a unit normal")


def _cut(vertices: np.ndarray, triangles: np.ndarray, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(K, 2, 3) segments where the plane crosses the triangles."""
    d = (vertices - origin) @ normal
    dt = d[triangles]
    crossing = (dt.min(axis=1) < 0) & (dt.max(axis=1) > 0)
    tri, dt = triangles[crossing], dt[crossing]
    ends = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        da, db = dt[:, a], dt[:, b]
        on = (da < 0) != (db < 0)
        t = np.where(on, da / np.where(on, da - db, 1.0), np.nan)
        ends.append(vertices[tri[:, a]] + t[:, None] * (vertices[tri[:, b]] - vertices[tri[:, a]]))
    stacked = np.stack(ends, axis=1)  # (K, 3 edges, 3); exactly two edges cross
    keep = ~np.isnan(stacked[:, :, 0])
    order = np.argsort(~keep, axis=1, kind="stable")[:, :2]
    return np.take_along_axis(stacked, order[:, :, None], axis=1)


def section(
    plane: Plane,
    label: str,
    base_T_part: np.ndarray,
    vertices: np.ndarray,
    triangles: np.ndarray | None,
    points: np.ndarray,
    deviation: np.ndarray,
) -> Section:
    """Cut the reference and the measured points with a plane given in the reference's frame.

    Args:
        plane: ``x,y,z,nx,ny,nz`` in the reference's frame.
        label: How the user wrote it.
        base_T_part: The part pose.
        vertices: The reference's vertices (or cloud points), base frame.
        triangles: The mesh's triangles; None for a reference cloud, whose points near the plane
            stand for the nominal profile.
        points: The measured points of the part, base frame.
        deviation: Their deviations (m).
    """
    rotation = base_T_part[:3, :3]
    origin = rotation @ np.asarray(plane[:3]) + base_T_part[:3, 3]
    normal = rotation @ np.asarray(plane[3:])
    normal /= np.linalg.norm(normal)
    axes = _plane_axes(normal)
    if triangles is not None:
        segments = _cut(vertices, triangles, origin, normal)
    else:
        near = vertices[np.abs((vertices - origin) @ normal) <= SECTION_SLAB_M]
        segments = np.stack([near, near], axis=1)
    slab = np.abs((points - origin) @ normal) <= SECTION_SLAB_M
    return Section(
        label,
        origin,
        axes,
        (segments - origin) @ axes.T,
        (points[slab] - origin) @ axes.T,
        deviation[slab],
    )
