"""Errors of the geometry package."""

from __future__ import annotations

from cellscan.recordings.errors import RecordingError


class GeometryError(RecordingError):
    """Root of every error raised by :mod:`cellscan.recordings.geometry` (bad mesh, cloud or PLY file)."""
