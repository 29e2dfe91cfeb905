"""click parameter types for the values cellscan options take: transforms, boxes, resolutions, vectors.

Each type validates its value where click parses it, so a malformed value is a usage error (exit 2) that
names the option and the value, before any stage starts. numpy and scipy are imported only when a
transform is converted, so ``cellscan --help`` stays light.
"""

from __future__ import annotations

import math
from typing import Any

import click

Vector3 = tuple[float, float, float]


def parse_numbers(text: str) -> tuple[float, ...]:
    """Split ``text`` at commas or spaces into finite floats.

    Raises:
        ValueError: An item is not a number, or is nan or infinite (the message says which).
    """
    values = []
    for item in text.replace(",", " ").split():
        try:
            value = float(item)
        except ValueError:
            raise ValueError(f"{item!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"{item!r} is not a finite number")
        values.append(value)
    return tuple(values)


class _Type(click.ParamType[Any]):
    """A parameter type whose help shows :attr:`metavar` (e.g. ``WIDTHxHEIGHT``) after the option."""

    metavar = "VALUE"

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        """The placeholder in the help text."""
        return self.metavar


class _NumbersType(_Type):
    """Base of the comma-separated number types: parses, then leaves the shape to :meth:`build`."""

    counts: tuple[int, ...] = ()
    expected = ""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """Parse the numbers and check their count, then :meth:`build` the value."""
        if not isinstance(value, str):
            return value  # already converted (a default, or a value passed in by Python)
        try:
            numbers = parse_numbers(value)
        except ValueError as exc:
            self.fail(f"{value!r}: {exc}; expected {self.expected}", param, ctx)
        if len(numbers) not in self.counts:
            self.fail(f"{value!r}: expected {self.expected}; got {len(numbers)} numbers", param, ctx)
        return self.build(numbers, value, param, ctx)

    def build(
        self, numbers: tuple[float, ...], value: str, param: click.Parameter | None, ctx: click.Context | None
    ) -> Any:
        """Turn the parsed numbers into the option's value."""
        return numbers


class FloatVector(_NumbersType):
    """``n`` comma-separated finite numbers, as a tuple of floats."""

    def __init__(self, n: int, unit: str = "") -> None:
        self.counts = (n,)
        self.expected = f"{n} numbers" + (f" ({unit})" if unit else "")
        self.name = f"{n} numbers"
        self.metavar = ",".join(["N"] * n)


class TransformType(_NumbersType):
    """A rigid transform ``x,y,z,roll,pitch,yaw`` or ``x,y,z,qx,qy,qz,qw`` (m, rad) as a row-major 4x4.

    The matrix is built by :func:`cellscan.pipeline.config.transform_from_table`, the function that reads
    transforms from the cell configuration, so the command line and the file give the same numbers.
    """

    name = "transform"
    metavar = "X,Y,Z,ROLL,PITCH,YAW"
    counts = (6, 7)
    expected = "x,y,z,roll,pitch,yaw or x,y,z,qx,qy,qz,qw (m, rad)"

    def build(
        self, numbers: tuple[float, ...], value: str, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[float, ...]:
        """The row-major 4x4, built as the cell configuration builds it."""
        from cellscan.pipeline.config import transform_from_table
        from cellscan.pipeline.errors import ConfigError

        xyz, rest = list(numbers[:3]), list(numbers[3:])
        table = {"xyz": xyz, "rpy": rest} if len(rest) == 3 else {"xyz": xyz, "quat_xyzw": rest}
        try:
            return transform_from_table(table, "transform")
        except ConfigError as exc:
            self.fail(f"{value!r}: {exc}", param, ctx)


class BoxType(_NumbersType):
    """An axis-aligned box ``xmin,ymin,zmin,xmax,ymax,zmax`` (m) as its two corners."""

    name = "box"
    metavar = "XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX"
    counts = (6,)
    expected = "xmin,ymin,zmin,xmax,ymax,zmax (m) with each min below its max"

    def build(
        self, numbers: tuple[float, ...], value: str, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[Vector3, Vector3]:
        """The lower and upper corners."""
        lo, hi = (numbers[0], numbers[1], numbers[2]), (numbers[3], numbers[4], numbers[5])
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            self.fail(f"{value!r}: expected {self.expected}", param, ctx)
        return lo, hi


class ResolutionType(_Type):
    """An image size ``WIDTHxHEIGHT`` in pixels, as ``(width, height)``."""

    name = "resolution"
    metavar = "WIDTHxHEIGHT"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """Parse ``WIDTHxHEIGHT``; fail unless both are positive integers."""
        if not isinstance(value, str):
            return value
        try:
            width, height = (int(v) for v in value.lower().split("x"))
        except ValueError:
            self.fail(f"{value!r}: expected WIDTHxHEIGHT such as 848x480", param, ctx)
        if width <= 0 or height <= 0:
            self.fail(f"{value!r}: width and height must be positive", param, ctx)
        return width, height


TRANSFORM = TransformType()
BOX = BoxType()
RESOLUTION = ResolutionType()


class Number(click.ParamType[float]):
    """A finite float within bounds; ``nan``, ``inf`` and out-of-range values are usage errors.

    click's ``FloatRange`` lets ``nan`` through (every comparison with it is false), and a stage would
    then fail far from the option, or not at all.
    """

    name = "number"

    def __init__(
        self, low: float | None = None, high: float | None = None, *, low_open: bool = False, unit: str = ""
    ) -> None:
        self.low, self.high, self.low_open, self.unit = low, high, low_open, unit

    def describe(self) -> str:
        """The accepted range, for messages and help."""
        unit = f" {self.unit}" if self.unit else ""
        if self.low is not None and self.high is not None:
            return (
                f"a number from {self.low:g}{' (excluded)' if self.low_open else ''} to {self.high:g}{unit}"
            )
        if self.low is not None:
            return f"a number {'above' if self.low_open else 'at least'} {self.low:g}{unit}"
        if self.high is not None:
            return f"a number at most {self.high:g}{unit}"
        return f"a finite number{unit}"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        """Parse and check the value."""
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number; expected {self.describe()}", param, ctx)
        too_low = self.low is not None and (number <= self.low if self.low_open else number < self.low)
        too_high = self.high is not None and number > self.high
        if not math.isfinite(number) or too_low or too_high:
            self.fail(f"{value!r}: expected {self.describe()}", param, ctx)
        return number


POSITIVE_M = Number(0.0, low_open=True, unit="m")
POSITIVE = Number(0.0, low_open=True)
NON_NEGATIVE_M = Number(0.0, unit="m")
CLOCK_OFFSET_S = Number(-4e9, 4e9, unit="s")
"""A clock offset: stamps are int64 nanoseconds, so an offset beyond about 9e9 s overflows them."""
COUNT = click.IntRange(min=1, max=1_000_000)
"""A count of points, observations or frames; beyond a million it is a typo (and must fit int64)."""
THREADS = click.IntRange(min=1, max=256)
