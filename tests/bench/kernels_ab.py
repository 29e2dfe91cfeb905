"""A/B speed of the cylinder merge: a base commit's code against this tree's, on the same frames.

The base commit is checked out with ``git worktree add`` into a temporary folder and each side is
imported through its own symlink farm (``cellscan/{pipeline,stages,recordings,reports}``) on
PYTHONPATH. Each side first merges once untimed (numba compiles its kernels into that tree's cache),
then the timed runs alternate old, new, old, new, ..., each in a fresh interpreter that loads the
cached kernels on a two-frame warm-up before the clock starts: a slow spell of a shared machine then
hits both sides. Every run also hashes the merged cloud's arrays, and one run a side writes the
stage's artefacts (cloud.ply, voxels.parquet) and the append baseline's cloud, whose bytes are
hashed: old and new must agree.

Run: ``python -m tests.bench.kernels_ab --base COMMIT --out tests/bench/results/kernels_ab.json``
(``make bench`` takes the base from ``KERNELS_BASE``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from .machine import machine_info
from .merge_bench import scan

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("pipeline", "stages", "recordings", "reports")
RESOLUTIONS = ((1280, 720), (848, 480))

CHILD = """
import hashlib, json, sys, time
from pathlib import Path
import numpy as np
from cellscan.stages.merge import MergeSettings, merge_frames
from cellscan.stages.merge.source import ingest_frames, read_camera
ingest, artefacts = Path(sys.argv[1]), sys.argv[2]
camera, _ = read_camera(ingest)

def digest(cloud):
    h = hashlib.sha256()
    for name in ("keys", "points", "normals", "n", "sigma", "uncertainty", "bound95"):
        h.update(np.ascontiguousarray(getattr(cloud, name)).tobytes())
    return h.hexdigest()

# Warm-up, outside the timing: numba loads its cached kernels on the first call.
merge_frames(iter([next(ingest_frames(ingest))] * 2), camera, MergeSettings("cylinder"))
t0, c0 = time.perf_counter(), time.process_time()
cloud = merge_frames(ingest_frames(ingest), camera, MergeSettings("cylinder"))
seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
out = {"frames": cloud.counts["frames"], "seconds": seconds, "cpu_seconds": cpu, "points": len(cloud.points),
       "cloud_sha256": digest(cloud), "counts": cloud.counts}
if artefacts != "-":
    from cellscan.stages.merge import merge
    files = {}
    for method in ("cylinder", "append"):
        folder = Path(artefacts) / method
        folder.mkdir(parents=True)
        merge(ingest, MergeSettings(method), folder)
        for name in ("cloud.ply", "voxels.parquet"):
            files[f"{method}/{name}"] = hashlib.sha256((folder / name).read_bytes()).hexdigest()
    out["artefacts_sha256"] = files
print(json.dumps(out))
"""


def git(*args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


def farm(root: Path, tree: Path) -> Path:
    """A folder whose ``cellscan`` package is the tree's packages (symlinks), for PYTHONPATH."""
    package = root / "cellscan"
    package.mkdir(parents=True)
    for name in PACKAGES:
        (package / name).symlink_to(tree / name)
    return root


def run_child(path: Path, ingest: Path, artefacts: Path | None = None) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(path)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(ingest), str(artefacts) if artefacts else "-"],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        cwd=path,
    )
    if out.returncode:
        raise RuntimeError(f"merge child under {path} failed:\n{out.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(out.stdout.splitlines()[-1])
    result["fps"] = round(result["frames"] / result["seconds"], 2)
    return result


def main() -> None:
    """Run the A/B and write the results file."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--base", required=True, help="The old code's commit.")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--runs", type=int, default=3, help="Timed runs a side and resolution.")
    args = parser.parse_args()
    base = git("rev-parse", args.base)
    result: dict[str, Any] = {
        "benchmark": "cylinder merge (default settings) fps, base commit's code vs this tree's, interleaved",
        "base_commit": base,
        "measured": machine_info(),
        "frames": args.frames,
        "runs_per_side": args.runs,
        "scene": "part_a, d415 noise (tests.bench.merge_bench.scan)",
        "resolutions": [],
    }
    with tempfile.TemporaryDirectory(prefix="kernels_ab_") as tmp_name:
        tmp = Path(tmp_name)
        old_tree = tmp / "base"
        git("worktree", "add", "--detach", str(old_tree), base)
        try:
            sides = {"old": farm(tmp / "farm_old", old_tree), "new": farm(tmp / "farm_new", REPO)}
            identical = True
            for width, height in RESOLUTIONS:
                ingest = scan("part_a", "d415", width, height, args.frames) / "ingest"
                row: dict[str, Any] = {"resolution": f"{width}x{height}"}
                first = {
                    side: run_child(path, ingest, tmp / f"out_{side}_{width}") for side, path in sides.items()
                }
                runs: dict[str, list[dict[str, Any]]] = {side: [] for side in sides}
                for _ in range(args.runs):
                    for side, path in sides.items():
                        runs[side].append(run_child(path, ingest))
                        print(side, row["resolution"], runs[side][-1]["fps"], file=sys.stderr)
                for side in sides:
                    fps = [r["fps"] for r in runs[side]]
                    cpu = [round(r["cpu_seconds"], 2) for r in runs[side]]
                    row[side] = {"fps_runs": fps, "fps_median": statistics.median(fps), "cpu_s_runs": cpu}
                row["new_over_old"] = round(row["new"]["fps_median"] / row["old"]["fps_median"], 3)
                # CPU seconds (all threads) are steadier than wall time on a shared machine.
                cpu_old, cpu_new = (statistics.median(row[side]["cpu_s_runs"]) for side in ("old", "new"))
                row["cpu_old_over_new"] = round(cpu_old / cpu_new, 3)
                hashes = {r["cloud_sha256"] for side in sides for r in [first[side], *runs[side]]}
                same_files = first["old"]["artefacts_sha256"] == first["new"]["artefacts_sha256"]
                same_counts = first["old"]["counts"] == first["new"]["counts"]
                row["output_identical"] = len(hashes) == 1 and same_files and same_counts
                row["cloud_sha256"] = sorted(hashes)
                row["artefacts_sha256"] = {side: first[side]["artefacts_sha256"] for side in sides}
                row["points"] = first["new"]["points"]
                identical &= row["output_identical"]
                result["resolutions"].append(row)
                print(json.dumps(row), file=sys.stderr)
            result["output_identical"] = identical
        finally:
            git("worktree", "remove", "--force", str(old_tree))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
