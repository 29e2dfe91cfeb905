"""Errors of the pipeline package."""

from __future__ import annotations


class PipelineError(Exception):
    """Root of every error raised by :mod:`cellscan.pipeline`; the message is one line."""


class ConfigError(PipelineError):
    """A cell configuration file or a command-line value is invalid."""


class WorkspaceError(PipelineError):
    """A workspace or one of its artefacts is missing or inconsistent."""
