"""Clocks of the drivers: what a stamp counts, how far it lags its data, and whether two clocks agree.

A capture can only be posed if the camera's frame stamps and the robot's joint-state stamps count the
same clock. The real drivers both put their stamps on the host **monotonic** clock: the camera through
librealsense's global time (device clock mapped onto the host wall clock, then moved to the monotonic
clock), the robot through the controller's own EGM clock mapped onto the host monotonic clock by
:class:`DeviceClockMapper`. Each driver describes its stamps in a :class:`ClockInfo`; :func:`check_clocks`
refuses a pair that cannot be related, and the capture records both in the recording.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cellscan.recordings.drivers.errors import DriverError

HOST_MONOTONIC = "host_monotonic"
"""Timebase of the real drivers' stamps: ``time.monotonic_ns()`` of the capturing host."""

MAX_LATENCY_NS = 200_000_000
"""Largest accepted lag of a frame or packet behind its stamp (0.2 s); more means the clocks disagree."""

MAX_SPREAD_NS = 20_000_000
"""Largest accepted spread (5th to 95th percentile) of that lag (20 ms)."""


@dataclass(frozen=True)
class ClockInfo:
    """What a driver's stamps count and how well that was checked.

    Attributes:
        timebase: The clock ``stamp_ns`` counts (``host_monotonic``, ``simulated``, ``recording``);
            two drivers can only be posed together when theirs are equal.
        source: How a stamp is made, in words (the device clock and the instant it marks).
        samples: Frames or packets the figures below were measured on (0: not measured).
        latency_ns: Median lag of arrival on the host behind the stamp.
        spread_ns: 5th to 95th percentile range of that lag.
        device_offset_ns: Host minus device clock, where the driver maps a device clock itself.
        notes: Anything else a user should know (clock steps seen, fallbacks taken).
    """

    timebase: str
    source: str
    samples: int = 0
    latency_ns: int | None = None
    spread_ns: int | None = None
    device_offset_ns: int | None = None
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """JSON-ready fields."""
        data = asdict(self)
        data["notes"] = list(self.notes)
        return data


def lag_stats(arrivals_ns: Sequence[int], stamps_ns: Sequence[int]) -> tuple[int, int]:
    """Median lag and its 5-95 % spread of arrivals behind stamps.

    Returns:
        ``(median_ns, spread_ns)``.

    Raises:
        DriverError: No samples, or the two sequences differ in length.
    """
    if not arrivals_ns or len(arrivals_ns) != len(stamps_ns):
        raise DriverError(
            f"clocks: {len(arrivals_ns)} arrivals and {len(stamps_ns)} stamps; expected equal, "
            "non-zero counts"
        )
    lag = np.asarray(arrivals_ns, dtype=np.int64) - np.asarray(stamps_ns, dtype=np.int64)
    lo, mid, hi = np.percentile(lag, [5, 50, 95])
    return round(float(mid)), round(float(hi - lo))


def check_lag(label: str, info: ClockInfo) -> None:
    """Refuse a clock whose stamps lie in the future or far in the past of their arrival.

    Args:
        label: The driver, for the message (``"camera"``, ``"robot"``).
        info: Its clock, with ``latency_ns`` and ``spread_ns`` measured.

    Raises:
        DriverError: Negative or excessive lag, or an excessive spread.
    """
    if info.latency_ns is None or info.spread_ns is None:
        return
    ms = info.latency_ns / 1e6
    if info.latency_ns < 0:
        raise DriverError(
            f"clocks: {label} stamps ({info.source}) lie {-ms:.1f} ms after their arrival on the host; "
            "the device and host clocks disagree"
        )
    if info.latency_ns > MAX_LATENCY_NS:
        raise DriverError(
            f"clocks: {label} data arrives {ms:.1f} ms after its stamp ({info.source}); expected under "
            f"{MAX_LATENCY_NS / 1e6:.0f} ms: the device and host clocks disagree"
        )
    if info.spread_ns > MAX_SPREAD_NS:
        raise DriverError(
            f"clocks: {label} arrival lag spreads over {info.spread_ns / 1e6:.1f} ms "
            f"({info.samples} samples); expected under {MAX_SPREAD_NS / 1e6:.0f} ms: the host is overloaded "
            "or the link is lossy"
        )


@dataclass(frozen=True)
class ClockCheck:
    """Two drivers' clocks, checked to be relatable."""

    camera: ClockInfo
    robot: ClockInfo

    def to_json(self) -> dict[str, Any]:
        """JSON-ready form, as written to the recording."""
        return {"camera": self.camera.to_json(), "robot": self.robot.to_json(), "related": True}


def check_clocks(camera: ClockInfo, robot: ClockInfo) -> ClockCheck:
    """Check that camera and robot stamps count the same clock and each lag is plausible.

    Raises:
        DriverError: Different timebases (the stamps cannot be related), or a lag check fails.
    """
    if camera.timebase != robot.timebase:
        raise DriverError(
            f"clocks: camera stamps count {camera.timebase} ({camera.source}) but joint states count "
            f"{robot.timebase} ({robot.source}); the two cannot be related, so no frame could be posed"
        )
    check_lag("camera", camera)
    check_lag("robot", robot)
    return ClockCheck(camera, robot)


@dataclass
class DeviceClockMapper:
    """Maps a device clock onto the host clock from packets stamped by both.

    Every packet gives ``host arrival - device stamp = offset + delay``, with a delay that is never
    negative and jitters by milliseconds. The least such difference over a sliding window is the
    offset plus the smallest delay: it is insensitive to jitter and follows a slow drift between the
    two clocks within the window.

    Args:
        window_ns: How much device time the minimum is taken over.
    """

    window_ns: int = 2_000_000_000
    _min: collections.deque[tuple[int, int]] = field(default_factory=collections.deque)

    def map(self, device_ns: int, host_ns: int) -> int:
        """Add a packet and return its device stamp on the host clock.

        Args:
            device_ns: The packet's stamp on the device clock.
            host_ns: Its arrival on the host clock.
        """
        diff = host_ns - device_ns
        # Monotonic deque of window minima: O(1) per packet.
        while self._min and self._min[-1][1] >= diff:
            self._min.pop()
        self._min.append((device_ns, diff))
        while self._min[0][0] < device_ns - self.window_ns:
            self._min.popleft()
        return device_ns + self._min[0][1]

    @property
    def offset_ns(self) -> int | None:
        """The current host-minus-device offset estimate (``None`` before the first packet)."""
        return self._min[0][1] if self._min else None


def percentile_spread(values_ns: Sequence[int]) -> int:
    """5th to 95th percentile range of a set of durations, ns (0 for fewer than two values)."""
    if len(values_ns) < 2:
        return 0
    lo, hi = np.percentile(np.asarray(values_ns, dtype=np.int64), [5, 95])
    return round(float(hi - lo))


def median_ns(values_ns: Sequence[int]) -> int:
    """Median of a set of durations, ns."""
    return round(float(np.median(np.asarray(values_ns, dtype=np.int64)))) if values_ns else 0
