"""Errors of the recordings package."""

from __future__ import annotations


class RecordingError(Exception):
    """Root of every error raised by :mod:`cellscan.recordings`.

    The message is one line that names the file, the topic or field, and what was expected.
    """


class RecordingFormatError(RecordingError):
    """A recording could not be opened or parsed (unknown format, truncated, corrupt)."""


class RecordingContentError(RecordingError):
    """A recording opened but its content is not what ingest needs (missing topic, bad encoding, ...)."""


class RobotModelError(RecordingError):
    """A robot model (URDF) could not be loaded or does not match the joint data."""
