"""32FC1 depth marks no data with NaN (REP 118): the merge treats it exactly as zero."""

from __future__ import annotations

import numpy as np

from cellscan.recordings.sim.synthetic import intrinsics, pose, render
from cellscan.stages.merge.source import PosedFrame
from cellscan.stages.merge.stage import MergeSettings, merge_frames


def _frames(no_data: float) -> list[PosedFrame]:
    camera = intrinsics(96, 54)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(24):  # two 5 s rounds
        base_T_camera = pose((0.01 * i, 0.0, 0.38), (np.pi + 0.02 * np.sin(i), 0.03 * np.cos(i), 0.0))
        depth = render(camera, base_T_camera, 0.0)
        depth = np.where(depth > 0, depth + rng.normal(0.0, 0.0003, depth.shape), 0.0).astype(np.float32)
        depth[::7, ::5] = 0.0
        depth[10:20, 30:50] = 0.0  # a hole wider than the local-depth stencil
        depth[depth == 0.0] = no_data
        frames.append(PosedFrame(i, i * 400_000_000, depth, 1.0, base_T_camera))
    return frames


def test_nan_depth_is_no_data_like_zero() -> None:
    camera = intrinsics(96, 54)
    zero = merge_frames(iter(_frames(0.0)), camera, MergeSettings())
    nan = merge_frames(iter(_frames(np.nan)), camera, MergeSettings())
    assert len(zero.points) > 1000
    np.testing.assert_array_equal(nan.keys, zero.keys)
    np.testing.assert_array_equal(nan.points, zero.points)
    assert nan.counts == zero.counts
