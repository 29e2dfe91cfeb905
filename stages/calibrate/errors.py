"""Errors of the calibrate stage."""

from __future__ import annotations

from cellscan.stages.errors import StageError


class CalibrateError(StageError):
    """The recording cannot give a hand-eye calibration (no plane, too few or too alike poses)."""


class UnobservableError(CalibrateError):
    """The poses leave a hand-eye direction undetermined: no full calibration is claimed."""
