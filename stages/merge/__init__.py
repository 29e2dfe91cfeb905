"""Merge: the paper's streaming voxel and cylinder merge, its baselines, and their evaluation.

The names below load their modules on first use, so :mod:`cellscan.stages.merge.choices` can be imported
(by the CLI, for its option choices) without numpy, numba and Open3D.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from cellscan.stages.merge.choices import METHODS

if TYPE_CHECKING:
    from cellscan.stages.merge.cylinder import CylinderMerge, CylinderSettings, VoxelCloud
    from cellscan.stages.merge.stage import (
        FollowSettings,
        MergeSettings,
        MergeSummary,
        merge,
        merge_follow,
        merge_frames,
    )

_MODULES = {
    "CylinderMerge": "cylinder",
    "CylinderSettings": "cylinder",
    "VoxelCloud": "cylinder",
    "FollowSettings": "stage",
    "MergeSettings": "stage",
    "MergeSummary": "stage",
    "merge": "stage",
    "merge_follow": "stage",
    "merge_frames": "stage",
}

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


def __getattr__(name: str) -> Any:
    module = _MODULES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
