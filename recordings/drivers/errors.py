"""Errors of the hardware drivers, and the lazy import of their optional libraries."""

from __future__ import annotations

import importlib
from typing import Any

from cellscan.recordings.errors import RecordingError


class DriverError(RecordingError):
    """A driver could not load its library, reach its device, or accept a command.

    The message is one line that names the device (or setting) and what to do about it.
    """


def import_extra(module: str, extra: str) -> Any:
    """Import an optional hardware library, or explain which extra installs it.

    The drivers call this from their constructors, so importing :mod:`cellscan.recordings.drivers`
    never needs the hardware libraries.

    Args:
        module: The module to import (``"pyrealsense2"``, ``"abb_robot_client.egm"``).
        extra: The cellscan extra that installs it (``"realsense"``, ``"abb"``).

    Returns:
        The module, typed ``Any`` because these libraries ship no type information.

    Raises:
        DriverError: The module (or a library it loads) cannot be imported.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DriverError(
            f"{module} is not available ({detail}); install it with: pip install 'cellscan[{extra}]'"
        ) from exc
