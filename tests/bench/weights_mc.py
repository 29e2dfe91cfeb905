"""Monte Carlo of one cylinder on a plane at sigma = 5 mm: the mean offset of the points it takes.

Unweighted, with the rays' density weight (z / z_c)^2 alone, and with the merge's weight
(z / z_c)^2 (a_c / a)^2 (``kernels._density_weight``), at views 0-60 degrees off the normal. The axis
is placed at random across the pixel grid, as a voxel is. Run: ``python -m tests.bench.weights_mc``.
"""

from __future__ import annotations

import numpy as np

from cellscan.recordings.models.kinematics import look_at
from cellscan.stages.merge import kernels

from .machine import machine_info

SIGMA, DISTANCE, RADIUS, HALF_HEIGHT, FOCAL_PX = 0.005, 0.37, 0.001, 0.010, 600.0


def offsets(tilt_deg: float, trials: int, seed: int = 0) -> dict[str, float]:
    """Mean offset (mm) of the accepted points along the normal, by weighting."""
    rng = np.random.default_rng(seed)
    tilt = np.radians(tilt_deg)
    pose = look_at(np.array([DISTANCE * np.sin(tilt), 0.0, DISTANCE * np.cos(tilt)]), np.zeros(3))
    grid = np.arange(-20, 21) / FOCAL_PX
    u, v = (a.ravel() for a in np.meshgrid(grid, grid))
    rays = np.column_stack([u, v, np.ones_like(u)]) @ pose[:3, :3].T  # camera z = 1, base frame
    depth = -pose[2, 3] / rays[:, 2]  # z-depth of each ray's hit on the z = 0 plane
    rows = []
    for _ in range(trials):
        z = depth + SIGMA * rng.standard_normal(len(depth))
        points = pose[:3, 3] + rays * z[:, None]
        gate = np.zeros(8)
        gate[:2], gate[5] = rng.uniform(-0.002, 0.002, 2), 1.0  # axis at a random place, normal up
        d = points - gate[:3]
        taken = (np.hypot(d[:, 0], d[:, 1]) < RADIUS) & (np.abs(d[:, 2]) <= HALF_HEIGHT)
        for i in np.flatnonzero(taken):
            w = kernels._density_weight(z[i], d[i, 0], d[i, 1], d[i, 2], d[i, 2], gate, pose)
            zc = z[i] - d[i] @ pose[:3, 2]
            rows.append((d[i, 2], (z[i] / zc) ** 2, w))
    s, w_density, w = np.array(rows).T
    return {
        "unweighted_mm": float(s.mean() * 1e3),
        "density_only_mm": float(np.average(s, weights=w_density) * 1e3),
        "weighted_mm": float(np.average(s, weights=w) * 1e3),
        "standard_error_mm": float(s.std() / np.sqrt(len(s)) * 1e3),
    }


def main() -> None:
    print(f"measured: {machine_info()}")
    for tilt in (0.0, 20.0, 40.0, 60.0):
        row = {k: round(v, 4) for k, v in offsets(tilt, 30_000).items()}
        print(f"{tilt:4.0f} deg: {row}")


if __name__ == "__main__":
    main()
