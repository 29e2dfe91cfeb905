"""Message stamps."""

from __future__ import annotations

from typing import Any


def stamp_ns(msg: Any, log_time_ns: int) -> int:
    """Header stamp in ns, or the log time when the message has no header or an unset (zero) stamp."""
    header = getattr(msg, "header", None)
    if header is None:
        return log_time_ns
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns > 0 else log_time_ns
