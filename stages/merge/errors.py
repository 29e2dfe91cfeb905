"""Errors of the merge stage."""

from __future__ import annotations

from cellscan.stages.errors import StageError


class MergeError(StageError):
    """The inputs cannot be merged."""
