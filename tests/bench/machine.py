"""Where a benchmark ran: the commit, its working tree's state, the CPU and the Python.

Every results file in ``tests/bench/results/`` records this as ``"measured"``, so that each figure
can be traced to the code and the machine that produced it. The bench scripts import it relatively
(``from .machine import machine_info``): they run as ``python -m tests.bench.NAME``, and strict mypy
reads ``tests/`` as a package base (``MYPYPATH=.mypy_shim:tests``), where this module is
``bench.machine``; an absolute ``tests.bench.machine`` would be the same file under a second name.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True, timeout=30
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def cpu_model() -> str:
    """The CPU's ``model name`` from /proc/cpuinfo, else what the platform module says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_info(kept_from: Path | None = None, kept: list[str] | None = None) -> dict[str, Any]:
    """``commit`` (HEAD), ``dirty`` (uncommitted changes to tracked files), ``cpu``, ``cores``, ``python``.

    Args:
        kept_from: The results file a run takes some of its rows from instead of measuring them.
        kept: The options that made it take rows from there (``--keep-speed``, ...): the options and
            that file's ``"measured"`` go under ``"kept"``.
    """
    commit = _git("rev-parse", "HEAD")
    # The results files themselves do not count: a bench run rewrites them before the next one starts.
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!tests/bench/results")
    info: dict[str, Any] = {
        "commit": commit or "unknown",
        "dirty": None if status is None else bool(status),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }
    if kept and kept_from is not None and kept_from.exists():
        previous = json.loads(kept_from.read_text()).get("measured", "unknown")
        info["kept"] = {"options": kept, "measured": previous}
    return info
