"""Voxel keys: a voxel's three integer coordinates packed into one int64.

One layout serves the whole merge: x in the lowest COORD_BITS bits, then y, then z, each coordinate
offset by BIAS so that negative ones pack. The layout is part of the artefacts, not an internal
detail: the hash tables' slots (``kernels.slot_of``) are taken from its bit fields, and the cloud's
voxels come out in ascending key order, so another layout would reorder the output.

``pack`` and ``unpack`` are compiled for the kernels; ``pack_cells`` and ``unpack_keys`` are their
numpy versions for whole arrays, bit for bit the same.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from cellscan.stages.merge.errors import MergeError

COORD_BITS = 21  # bits per coordinate: +-2^20 voxels, +-2 km at 2 mm
BIAS = 1 << (COORD_BITS - 1)  # added to a coordinate before packing
MASK = (1 << COORD_BITS) - 1  # one coordinate's bits
X_SHIFT = 0
Y_SHIFT = COORD_BITS
Z_SHIFT = 2 * COORD_BITS
SHIFTS = (X_SHIFT, Y_SHIFT, Z_SHIFT)


@nb.njit(cache=True, inline="always")
def pack(ix: int, iy: int, iz: int) -> np.int64:
    """Pack three voxel coordinates into one key (coordinates beyond +-BIAS wrap around)."""
    return np.int64(
        (((ix + BIAS) & MASK) << X_SHIFT)
        | (((iy + BIAS) & MASK) << Y_SHIFT)
        | (((iz + BIAS) & MASK) << Z_SHIFT)
    )


@nb.njit(cache=True, inline="always")
def unpack(key: np.int64) -> tuple[int, int, int]:
    """The three voxel coordinates of a key."""
    return (
        int((key >> X_SHIFT) & MASK) - BIAS,
        int((key >> Y_SHIFT) & MASK) - BIAS,
        int((key >> Z_SHIFT) & MASK) - BIAS,
    )


def pack_cells(cells: np.ndarray, checked: bool = False) -> np.ndarray:
    """Keys of (N, 3) int64 voxel coordinates, as ``pack``.

    Raises:
        MergeError: ``checked`` and a coordinate lies beyond the +-BIAS voxels a key can address
            (unchecked, it would wrap around onto another voxel's key).
    """
    shifted = cells + BIAS
    if checked and len(shifted) and (shifted.min() < 0 or shifted.max() > MASK):
        raise MergeError(f"a point lies more than {BIAS} voxels from the origin; check the poses and units")
    return np.asarray(
        ((shifted[:, 0] & MASK) << X_SHIFT)
        | ((shifted[:, 1] & MASK) << Y_SHIFT)
        | ((shifted[:, 2] & MASK) << Z_SHIFT)
    )


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel coordinates of packed keys, as ``unpack``."""
    return np.column_stack([((keys >> shift) & MASK) - BIAS for shift in SHIFTS])
