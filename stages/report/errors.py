"""Errors of the report stage."""

from __future__ import annotations

from cellscan.stages.errors import StageError


class ReportError(StageError):
    """The reference or the cloud cannot be compared."""
