"""Errors of the recording formats package."""

from __future__ import annotations

from cellscan.recordings.errors import RecordingError


class FormatsError(RecordingError):
    """Root of every error raised by :mod:`cellscan.recordings.formats`."""


class RecordingFormatError(FormatsError):
    """A recording could not be opened or parsed (unknown format, truncated, corrupt)."""


class RecordingContentError(FormatsError):
    """A recording opened but its content is not what ingest needs (missing topic, bad encoding, ...)."""


class ArchiveFormatError(RecordingFormatError):
    """An industrial_reconstruction archive is incomplete, or holds a file its writer would not write."""
