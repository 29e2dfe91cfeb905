"""Errors of the robot and camera models package."""

from __future__ import annotations

from cellscan.recordings.errors import RecordingError


class ModelsError(RecordingError):
    """Root of every error raised by :mod:`cellscan.recordings.models`."""


class RobotModelError(ModelsError):
    """A robot model (URDF) could not be loaded or does not match the joint data."""


class IKError(ModelsError):
    """No joint positions reach the target pose within tolerance and joint limits."""
