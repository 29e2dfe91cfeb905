"""The root error of the recordings layer; each subpackage's ``errors.py`` derives its own from it."""

from __future__ import annotations


class RecordingError(Exception):
    """Root of every error raised by :mod:`cellscan.recordings` and its subpackages.

    The message is one line that names the file, the topic or field, and what was expected.
    """
