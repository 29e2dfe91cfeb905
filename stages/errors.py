"""The root error of the stages layer; each stage's ``errors.py`` derives its own from it."""

from __future__ import annotations


class StageError(Exception):
    """Root of every error a stage raises on bad input; the message is one line naming file and field."""
