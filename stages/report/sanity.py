"""Checks that the reference and the cloud describe the same thing in the same place and units.

A reference in millimetres is a thousand times too large in metres, and a wrong part pose puts it
beside the cloud; compared regardless, both give plausible-looking numbers from the few points that
happen to lie near it. These checks stop the report with the likely cause instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cellscan.stages.report.background import inside, reference_box
from cellscan.stages.report.errors import ReportError

TOO_LARGE = 20.0
"""A reference this many times larger than the whole cloud is in the wrong unit."""
MIN_POINTS_NEAR = 10
MIN_SHARE_NEAR = 0.01
"""At least this share of the cloud (and :data:`MIN_POINTS_NEAR` points) lies in the reference's box."""
MIN_SHARE_CLOSE = 0.10
"""At least this share of the points in the reference's box lies within the comparison distance."""


def _size(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def _mm(vector: np.ndarray) -> str:
    return "(" + ", ".join(f"{v * 1e3:.0f}" for v in vector) + ") mm"


def check_units(reference_path: Path, reference_points: np.ndarray, cloud: np.ndarray) -> None:
    """Stop when the reference is far larger than the cloud: a file in millimetres or inches.

    Raises:
        ReportError: The reference is :data:`TOO_LARGE` times larger than the cloud.
    """
    ref, seen = _size(reference_points), max(_size(cloud), 1e-9)
    ratio = ref / seen
    if ratio < TOO_LARGE:
        return
    unit = "millimetres" if ratio > 200 else "centimetres or inches"
    raise ReportError(
        f"{reference_path}: the reference is {ref:.3g} m across but the whole cloud only {seen:.3g} m: "
        f"it is probably in {unit}; convert it to metres"
    )


def check_pose(
    reference_path: Path,
    reference_points: np.ndarray,
    cloud: np.ndarray,
    deviation: np.ndarray,
    base_T_part: np.ndarray,
    max_distance_m: float,
) -> None:
    """Stop when the placed reference is not where the cloud is.

    Raises:
        ReportError: Too few points lie in the reference's box grown by the comparison distance, or too
            few of those lie within the comparison distance of the reference.
    """
    box = reference_box(reference_points, max_distance_m)
    near = inside(cloud, box)
    translation = base_T_part[:3, 3]
    hint = "check the part pose (--part-pose or [part] base_T_part; metres and radians)"
    if float(np.linalg.norm(translation)) > 10.0:
        hint += f"; its translation is {np.linalg.norm(translation):.0f} m: millimetres given as metres?"
    if near.sum() < max(MIN_POINTS_NEAR, MIN_SHARE_NEAR * len(cloud)):
        raise ReportError(
            f"{reference_path}: the reference placed by the part pose spans {_mm(box[0])} .. {_mm(box[1])} "
            f"but only {int(near.sum())} of the {len(cloud)} points, which span "
            f"{_mm(cloud.min(axis=0))} .. {_mm(cloud.max(axis=0))}, lie in it; {hint}"
        )
    close = float(np.mean(np.abs(deviation[near]) <= max_distance_m))
    if close < MIN_SHARE_CLOSE:
        raise ReportError(
            f"{reference_path}: only {close:.1%} of the {int(near.sum())} points around the reference lie "
            f"within {max_distance_m * 1e3:.1f} mm of it: the part pose is probably off by more than that "
            f"(an offset or a rotation); {hint}"
        )
