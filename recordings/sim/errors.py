"""Errors of the simulated cell package."""

from __future__ import annotations

from cellscan.recordings.errors import RecordingError


class SimError(RecordingError):
    """Root of every error raised by :mod:`cellscan.recordings.sim`."""


class SceneError(SimError):
    """An unknown scene name, or a scene file that cannot be read."""


class ScriptedTrajectoryError(SimError):
    """A scripted trajectory cannot be built for the part and robot given."""
