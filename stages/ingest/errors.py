"""Errors of the ingest stage."""

from __future__ import annotations

from cellscan.stages.errors import StageError


class IngestError(StageError):
    """The recording cannot be turned into ingest artefacts."""
