"""A dry run of a cell: start both drivers, read their clocks, and stop, without executing a trajectory.

:func:`check_cell` runs every check a capture's start runs (devices, options, controller state, EGM,
both clocks) and reads a few frames, but never calls ``execute``: the ABB driver holds the arm where it
stands while EGM runs and ends EGM cleanly, so the robot does not move.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cellscan.recordings.drivers.base import CameraDriver, RobotDriver
from cellscan.recordings.drivers.clocks import ClockCheck, ClockInfo, check_clocks
from cellscan.recordings.drivers.errors import DriverError

CHECK_FRAMES = 30
"""Frames a dry run reads after the camera's start (about a second at 30 fps)."""


@dataclass(frozen=True)
class CellReport:
    """What a dry run found.

    Attributes:
        lines: One line per finding, for the screen.
        clocks: Both drivers' clocks, checked to be relatable.
    """

    lines: tuple[str, ...]
    clocks: ClockCheck


def check_cell(camera: CameraDriver, robot: RobotDriver, frames: int = CHECK_FRAMES) -> CellReport:
    """Start the camera, read ``frames`` frames, stop it; start the robot, stop it; check both clocks.

    Args:
        camera: A camera driver, not started.
        robot: A robot driver, not started.
        frames: Frames to read from the camera.

    Raises:
        DriverError: Any check of either driver's start fails, the camera delivers no frame, or the
            clocks cannot be related.
    """
    lines: list[str] = []
    with camera:
        intr = camera.intrinsics
        lines.append(
            f"camera: {_name(camera)} {intr.width}x{intr.height}, fx {intr.fx:.1f} fy {intr.fy:.1f}, "
            f"{camera.depth_unit_m * 1000:g} mm per count"
        )
        settings: dict[str, Any] = getattr(camera, "settings", {})
        if settings:
            lines.append("camera options: " + ", ".join(f"{k} {v:g}" for k, v in sorted(settings.items())))
        seen, valid = 0, 0.0
        for frame in camera.frames():
            seen += 1
            valid = float(np.count_nonzero(frame.depth)) / frame.depth.size
            if seen >= frames:
                break
        if seen == 0:
            raise DriverError(f"check: {_name(camera)} delivered no frame")
        lines.append(f"camera frames: {seen} read, {valid:.0%} of the last frame's pixels have depth")
        camera_clock = camera.clock_info
    with robot:
        controller: dict[str, str] = getattr(robot, "controller", {})
        if controller:
            lines.append("robot: " + ", ".join(f"{k} {v}" for k, v in controller.items()))
        robot_clock = robot.clock_info
    clocks = check_clocks(camera_clock, robot_clock)
    lines.append(_clock_line("camera clock", camera_clock))
    lines.append(_clock_line("robot clock", robot_clock))
    lines.append(f"clocks: both stamp on {camera_clock.timebase}; they can be related")
    return CellReport(tuple(lines), clocks)


def _name(driver: object) -> str:
    serial = getattr(driver, "serial", "")
    return f"{type(driver).__name__} {serial}".strip()


def _clock_line(label: str, info: ClockInfo) -> str:
    parts = [f"{label}: {info.source}"]
    if info.latency_ns is not None:
        parts.append(f"lag {info.latency_ns / 1e6:.2f} ms")
    if info.spread_ns is not None:
        parts.append(f"spread {info.spread_ns / 1e6:.2f} ms over {info.samples} samples")
    if info.device_offset_ns is not None:
        parts.append(f"host minus device {info.device_offset_ns / 1e9:.6f} s")
    parts.extend(info.notes)
    return "; ".join(parts)
