"""Native libraries' own stderr output, captured so it reaches the user as part of one clear message."""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager


@contextmanager
def native_stderr() -> Iterator[Callable[[], list[str]]]:
    """Capture what C/C++ code writes to file descriptor 2 inside the block.

    urdfdom (through pinocchio) prints its parse errors to stderr, with their cause, and raises an
    exception that has lost it. Python's ``sys.stderr`` is flushed first so nothing of ours is caught.

    Yields:
        A function returning the captured lines (complete once the block has ended).
    """
    lines: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lambda: lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines.extend(sink.read().decode(errors="replace").splitlines())
