"""Compile the numba kernels into their cache once, at set-up, so a user's first run is at full speed.

numba compiles a kernel on its first call and keeps the machine code in ``__pycache__`` (``cache=True``);
without this the first merge and report after an install spend their first seconds compiling. ``make
setup`` runs ``python -m cellscan.pipeline.warm``: a default merge of a few synthetic frames of a plane,
seen over two rounds so every kernel of the default path runs, and exact distances to a mesh.
"""

from __future__ import annotations

import time

import numpy as np


def compile_kernels() -> float:
    """Merge synthetic frames with the default settings, as uint16 counts and as float metres.

    numba compiles one specialisation per argument type, so both depth types a recording can hold
    (16UC1 counts, 32FC1 metres) are merged.

    Returns:
        The seconds it took.
    """
    from cellscan.recordings.sim.synthetic import intrinsics, pose, render
    from cellscan.stages.merge.source import PosedFrame
    from cellscan.stages.merge.stage import MergeSettings, merge_frames

    camera = intrinsics(96, 54)
    rng = np.random.default_rng(0)
    metres, counts = [], []
    for i in range(24):  # 0.4 s apart: two 5 s rounds
        base_T_camera = pose((0.01 * i, 0.0, 0.38), (np.pi + 0.02 * np.sin(i), 0.03 * np.cos(i), 0.0))
        depth = render(camera, base_T_camera, 0.0)
        noisy = np.where(depth > 0, depth + rng.normal(0.0, 0.0003, depth.shape), 0.0)
        stamp = i * 400_000_000
        metres.append(PosedFrame(i, stamp, noisy.astype(np.float32), 1.0, base_T_camera))
        counts.append(PosedFrame(i, stamp, np.rint(noisy * 1000).astype(np.uint16), 0.001, base_T_camera))
    t0 = time.perf_counter()
    for frames in (counts, metres):
        if len(merge_frames(iter(frames), camera, MergeSettings()).points) == 0:
            raise RuntimeError("the warm-up merge kept no point; the synthetic plane is out of range")
    return time.perf_counter() - t0


def compile_distances() -> float:
    """Exact point-to-triangle distances to a box (the report's and the evaluation's kernels)."""
    import open3d as o3d

    from cellscan.recordings.geometry.surface import Surface, signed_distances

    t0 = time.perf_counter()
    box = Surface(o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.1))
    signed_distances(np.random.default_rng(0).uniform(-0.05, 0.15, (64, 3)), box)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print("compiling the numba kernels into their cache (once per install) ...", flush=True)
    print(f"done in {compile_kernels() + compile_distances():.1f} s")
