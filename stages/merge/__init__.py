"""Merge: the paper's streaming voxel and cylinder merge, its baselines, and their evaluation."""

from cellscan.stages.merge.cylinder import CylinderMerge, CylinderSettings, VoxelCloud
from cellscan.stages.merge.stage import (
    METHODS,
    OUTPUTS,
    FollowSettings,
    MergeSettings,
    MergeSummary,
    merge,
    merge_follow,
    merge_frames,
)

__all__ = [
    "METHODS",
    "OUTPUTS",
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
