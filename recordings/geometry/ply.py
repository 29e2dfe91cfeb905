"""Binary PLY with per-point properties beyond what open3d writes (n, sigma, uncertainty, ...)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cellscan.recordings.geometry.errors import GeometryError

_TYPES = {"f4": "float", "f8": "double", "i4": "int", "u1": "uchar", "i8": "int64"}
_NAMES = {v: k for k, v in _TYPES.items()} | {"float32": "f4", "float64": "f8", "int32": "i4", "uint8": "u1"}


def write_ply(path: Path, columns: dict[str, np.ndarray], comments: list[str] | None = None) -> None:
    """Write equal-length 1-D columns as a binary little-endian PLY vertex list (atomically).

    Float64 columns are written as double, so positions keep their full precision.
    """
    n = len(next(iter(columns.values())))
    dtype = np.dtype([(name, np.asarray(col).dtype.newbyteorder("<")) for name, col in columns.items()])
    table = np.empty(n, dtype=dtype)
    for name, col in columns.items():
        table[name] = col
    header = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments or [])]
    header.append(f"element vertex {n}")
    for name in columns:
        header.append(f"property {_TYPES[dtype[name].str[1:]]} {name}")
    header.append("end_header")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with tmp.open("wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(table.tobytes())
    tmp.replace(path)


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """Read a binary little-endian PLY vertex list written by :func:`write_ply` (or alike).

    Raises:
        GeometryError: Not a binary little-endian PLY with one vertex element.
    """
    with path.open("rb") as f:
        if f.readline().strip() != b"ply":
            raise GeometryError(f"{path}: not a PLY file")
        fields, count = [], 0
        for raw in f:
            line = raw.decode(errors="replace").strip()
            if line == "end_header":
                break
            parts = line.split()
            if parts[:2] == ["format", "ascii"] or parts[:2] == ["format", "binary_big_endian"]:
                raise GeometryError(f"{path}: {parts[1]} PLY; expected binary_little_endian")
            if parts[:2] == ["element", "vertex"]:
                count = int(parts[2])
            elif parts[0] == "property" and len(parts) == 3:
                fields.append((parts[2], "<" + _NAMES[parts[1]]))
        data = np.frombuffer(f.read(), dtype=np.dtype(fields), count=count)
    return {name: data[name].copy() for name, _ in fields}
