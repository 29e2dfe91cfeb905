"""Depth-camera intrinsics from ``sensor_msgs/CameraInfo``, represented by pycolmap camera models.

ROS (like OpenCV) puts the centre of pixel (u, v) at image coordinates (u, v); COLMAP puts it at
(u + 0.5, v + 0.5). The COLMAP camera therefore gets the principal point shifted by half a pixel, and
pixel centres are queried at (u + 0.5, v + 0.5): the same rays, with no half-pixel bias.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import pycolmap

from cellscan.recordings.formats.errors import RecordingContentError

BROWN = ("plumb_bob", "brown conrady", "brown_conrady", "inverse brown conrady")
RATIONAL = ("rational_polynomial",)
FISHEYE = ("equidistant", "kannala brandt4", "kannala_brandt4")


def _field(msg: Any, name: str) -> Any:
    # rosbags keeps ROS 1 CameraInfo field names (K, D) and ROS 2's (k, d).
    return getattr(msg, name.lower(), None) if hasattr(msg, name.lower()) else getattr(msg, name.upper())


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics of the depth stream, in ROS conventions (pixel centre at integer coordinates).

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels (ROS convention).
        cy: Principal point y, pixels (ROS convention).
        distortion_model: The CameraInfo distortion model name.
        distortion: The distortion coefficients as recorded.
        frame_id: The optical frame the depth is expressed in.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str
    distortion: tuple[float, ...]
    frame_id: str

    @classmethod
    def from_camera_info(cls, msg: Any, where: str) -> CameraIntrinsics:
        """Read a rosbags ``CameraInfo`` message.

        Raises:
            RecordingContentError: Zero size or focal length, a non-finite K or D, or an unsupported
                distortion model.
        """
        k = np.asarray(_field(msg, "K"), dtype=float)
        d = tuple(float(x) for x in np.asarray(_field(msg, "D"), dtype=float))
        intr = cls(
            width=int(msg.width),
            height=int(msg.height),
            fx=float(k[0]),
            fy=float(k[4]),
            cx=float(k[2]),
            cy=float(k[5]),
            distortion_model=str(msg.distortion_model),
            distortion=d,
            frame_id=str(msg.header.frame_id),
        )
        if not (np.all(np.isfinite(k)) and all(np.isfinite(d))):
            raise RecordingContentError(
                f"{where}: camera_info K {k.tolist()} or D {list(d)} holds a non-finite number; "
                "expected a calibrated camera"
            )
        if intr.width <= 0 or intr.height <= 0 or intr.fx <= 0 or intr.fy <= 0:
            raise RecordingContentError(
                f"{where}: camera_info has size {intr.width}x{intr.height} and focal length "
                f"({intr.fx}, {intr.fy}); expected positive values"
            )
        intr.colmap_model()  # validate the distortion model now, not in a later stage
        return intr

    def colmap_model(self) -> tuple[str, list[float]]:
        """Return the COLMAP model name and its parameters (COLMAP's half-pixel convention)."""
        base = [self.fx, self.fy, self.cx + 0.5, self.cy + 0.5]
        coeffs = list(self.distortion)
        name = self.distortion_model.lower()
        if not any(coeffs):
            return "PINHOLE", base
        if name in BROWN[:3] and len(coeffs) in (4, 5):
            return "FULL_OPENCV", [*base, *coeffs[:4], ([*coeffs, 0.0])[4], 0.0, 0.0, 0.0]
        if name in RATIONAL and len(coeffs) >= 8:
            return "FULL_OPENCV", base + coeffs[:8]
        if name in FISHEYE and len(coeffs) >= 4:
            return "OPENCV_FISHEYE", base + coeffs[:4]
        raise RecordingContentError(
            f"camera_info distortion model {self.distortion_model!r} with {len(coeffs)} non-zero-ish "
            "coefficients is not supported; expected plumb_bob, rational_polynomial or equidistant"
        )

    def colmap_camera(self) -> pycolmap.Camera:
        """Return the pycolmap camera of these intrinsics."""
        model, params = self.colmap_model()
        return pycolmap.Camera(model=model, width=self.width, height=self.height, params=params)

    @cached_property
    def rays(self) -> np.ndarray:
        """Per-pixel rays (x/z, y/z, 1) in the optical frame, shape (height, width, 3), float64."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        centres = np.column_stack([u.ravel() + 0.5, v.ravel() + 0.5]).astype(np.float64)
        xy = np.asarray(self.colmap_camera().cam_from_img(centres), dtype=np.float64)
        return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1).reshape(self.height, self.width, 3)

    def backproject(self, depth_m: np.ndarray) -> np.ndarray:
        """Back-project a depth image (metres along the optical axis) to points in the optical frame.

        Args:
            depth_m: (height, width) depth in metres; zero or NaN pixels are dropped.

        Returns:
            (N, 3) points, metres, in row-major pixel order.
        """
        if depth_m.shape != (self.height, self.width):
            raise ValueError(f"depth image is {depth_m.shape}; expected {(self.height, self.width)}")
        mask = np.isfinite(depth_m) & (depth_m > 0)
        return np.asarray(self.rays[mask] * depth_m[mask][:, None], dtype=np.float64)
