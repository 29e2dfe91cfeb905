"""The voxel-key module: one layout, the compiled and numpy versions bit for bit the same."""

from __future__ import annotations

import numpy as np
import pytest

from cellscan.stages.merge import baselines, keys, layout
from cellscan.stages.merge.errors import MergeError


def test_compiled_and_numpy_packing_agree() -> None:
    rng = np.random.default_rng(0)
    cells = rng.integers(-keys.BIAS, keys.BIAS, (200, 3))
    packed = keys.pack_cells(cells)
    assert [int(keys.pack(*c)) for c in cells.tolist()] == packed.tolist()
    assert np.array_equal(keys.unpack_keys(packed), cells)
    assert [keys.unpack(np.int64(k)) for k in packed.tolist()] == [tuple(c) for c in cells.tolist()]
    # The layout: x lowest, then y, then z.
    assert int(keys.pack(1, 0, 0)) - int(keys.pack(0, 0, 0)) == 1 << keys.X_SHIFT
    assert int(keys.pack(0, 1, 0)) - int(keys.pack(0, 0, 0)) == 1 << keys.Y_SHIFT
    assert int(keys.pack(0, 0, 1)) - int(keys.pack(0, 0, 0)) == 1 << keys.Z_SHIFT


def test_checked_packing_rejects_coordinates_out_of_reach() -> None:
    with pytest.raises(MergeError):
        keys.pack_cells(np.array([[keys.BIAS, 0, 0]]), checked=True)
    keys.pack_cells(np.array([[keys.BIAS - 1, -keys.BIAS, 0]]), checked=True)


def test_voxel_accumulator_means_come_out_x_major() -> None:
    grid = baselines.VoxelAccumulator(1.0)
    cells = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0], [-1, 5, 5], [0, 0, 0]])
    grid.add(cells + 0.5)
    means, counts = grid.means()
    order = np.lexsort(cells.T[::-1])
    assert np.array_equal(means, cells[order] + 0.5)
    assert counts.tolist() == [1] * len(cells)


def test_limits_slots() -> None:
    limits = layout.make_limits(
        0.3, 0.45, (-1, -2, -3), (1, 2, 3), (-0.5, 0.5, -0.4, 0.4), (600, 610, 320, 240)
    )
    assert limits.shape == (layout.LIMITS_SIZE,)
    assert limits[layout.RANGE_MAX] == 0.45
    assert limits[layout.BOX_LO + 2] == -3
    assert limits[layout.BOX_HI + 1] == 2
    assert limits[layout.IMAGE_Y_MIN] == -0.4
    assert (limits[layout.FX], limits[layout.CY]) == (600, 240)
