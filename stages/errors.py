"""Errors of the stages package."""

from __future__ import annotations


class StageError(Exception):
    """Root of every error a stage raises on bad input; the message is one line naming file and field."""


class IngestError(StageError):
    """The recording cannot be turned into ingest artefacts."""
