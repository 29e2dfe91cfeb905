"""Recording formats and compressions, in a module without heavy imports so the CLI can offer them."""

from __future__ import annotations

from typing import Literal, get_args

Format = Literal["ros1", "ros2-mcap", "ros2-sqlite3", "mcap-ros1", "mcap-ros2"]
FORMATS: tuple[Format, ...] = get_args(Format)
Compression = Literal["none", "lz4", "bz2", "zstd"]
