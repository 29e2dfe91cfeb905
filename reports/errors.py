"""Errors of the reports package."""

from __future__ import annotations


class ReportsError(Exception):
    """Root of every error raised by :mod:`cellscan.reports`; the message is one line naming the file."""


class CompareError(ReportsError):
    """Workspaces cannot be set side by side (a report is missing or unreadable)."""
