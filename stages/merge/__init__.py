"""Merge: the paper's streaming voxel and cylinder merge, its baselines, and their evaluation."""

from cellscan.stages.merge.cylinder import CylinderMerge, CylinderSettings, VoxelCloud
from cellscan.stages.merge.stage import (
    METHODS,
    FollowSettings,
    MergeSettings,
    MergeSummary,
    merge,
    merge_follow,
    merge_frames,
)

__all__ = [
    "METHODS",
    "CylinderMerge",
    "CylinderSettings",
    "FollowSettings",
    "MergeSettings",
    "MergeSummary",
    "VoxelCloud",
    "merge",
    "merge_follow",
    "merge_frames",
]
