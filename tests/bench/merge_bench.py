"""Merge benchmark: accuracy, speed, memory and uncertainty honesty, beside Open3D TSDF in one run.

- Accuracy: simulated scans (ground truth) of parts A-D and the plate, at the D415 noise formula and
  at the paper's sigma = 5 mm (and part A at D415 noise with flying pixels), merged by the cylinder
  merge and by the baselines at the same voxel size; mean, RMS, p95 and max distance to the true
  surface, over all output points and over those on the surface observable within the acceptable
  range (the same surface for every method), and coverage of the observable surface.
- Speed: frames per second of the whole merge (reading the ingest artefacts included) at 848x480 and
  1280x720, as a ratio to TSDF integration on the same frames.
- Memory: peak RSS of the merge for 300, 900 and 2700 frames of the same scan (its frames fed 1, 3
  and 9 times, stamps continuing).
- Uncertainty honesty: share of points whose true error is within the predicted 95 % bound, and the
  error against n (log-log data and an SVG plot).

Run: ``make bench`` (or ``python -m tests.bench.merge_bench --out FILE``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .machine import machine_info

BENCH_DIR = Path(__file__).resolve().parents[2] / "bench" / "work"
# cylinder: the default (gate="hybrid"); cylinder_point: gate="point", the paper's rule for every voxel;
# cylinder_full: neighbours="cylinder" (N_i = every voxel the cylinder reaches); cylinder_borrow:
# borrow_normals=True (a voxel whose neighbourhood is not flat takes its flat neighbours' normal).
METHODS = (
    "cylinder",
    "cylinder_point",
    "cylinder_full",
    "cylinder_borrow",
    "tsdf",
    "tsdf_range",
    "append",
    "append_range",
)
CYLINDER_VARIANTS = {
    "cylinder": {},
    "cylinder_point": {"gate": "point"},
    "cylinder_full": {"neighbours": "cylinder"},
    "cylinder_borrow": {"borrow_normals": True},
}
ACCURACY_SCENES = ("part_a", "part_b", "part_c", "part_d", "plate")
# The simulator's depth models by the name the rows carry: its presets, and D415 noise with flying
# pixels (half the depth-edge pixels take a depth between the edge and the background: no public
# figure gives a D415's rate, so it is a stress case, run on part A only).
NOISE_MODELS: dict[str, tuple[str, dict[str, float]]] = {
    "d415": ("d415", {}),
    "paper": ("paper", {}),
    "flying": ("d415", {"flying_pixel_rate": 0.5}),
}
ACCURACY_SCANS = (*((s, n) for s in ACCURACY_SCENES for n in ("d415", "paper")), ("part_a", "flying"))


def scan(scene: str, noise: str, width: int, height: int, frames: int) -> Path:
    """A simulated scan, ingested (generated once under bench/work)."""
    from cellscan.pipeline.runner import run_stage
    from cellscan.recordings.sim.depth_camera import DepthNoiseModel
    from cellscan.recordings.sim.scan import SimScanSpec, simulate_capture
    from cellscan.stages.ingest import IngestSettings

    name = f"{scene}_{noise}_{width}x{height}_{frames}"
    recording, ws = BENCH_DIR / name, BENCH_DIR / f"{name}.ws"
    if not (recording / "metadata.yaml").exists():
        BENCH_DIR.mkdir(parents=True, exist_ok=True)
        preset, overrides = NOISE_MODELS[noise]
        model = DepthNoiseModel.preset(preset, **overrides)  # type: ignore[arg-type]
        spec = SimScanSpec(scene=scene, width=width, height=height, noise=model, seed=1)
        simulate_capture(recording, spec, max_frames=frames)
    run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    return ws


# The simulated cells put the table and the parts' faces on planes of the voxel grid (z = 0, 100 mm,
# 160 mm, ...). A surface exactly between two layers of voxel centres is a lucky case for TSDF: its
# zero crossing then sits halfway between two equally noisy SDF samples (median error 0.02 mm at
# sigma = 5 mm on the plate's plane, against 0.11 mm 0.3 mm off it). A real part is nowhere near so
# aligned, so the accuracy rows move every scan, for every method, by this fixed sub-voxel offset
# (the frames' poses) and move the clouds back before measuring.
GRID_OFFSET_M = np.array([0.0003, 0.0007, 0.0010])


def offset_frames(frames: Any) -> Any:
    """The frames with the base frame moved by GRID_OFFSET_M."""
    for frame in frames:
        base_T_camera = frame.base_T_camera.copy()
        base_T_camera[:3, 3] += GRID_OFFSET_M
        yield dataclasses.replace(frame, base_T_camera=base_T_camera)


def merged(ws: Path, method: str, noise: str) -> tuple[Any, float]:
    """Merge an ingested scan with a method, moved by GRID_OFFSET_M and back; (cloud, seconds)."""
    from cellscan.stages.merge import CylinderSettings, MergeSettings, baselines, merge_frames
    from cellscan.stages.merge.source import ingest_frames, read_camera

    camera, _ = read_camera(ws / "ingest")
    # The cylinder's normals need a neighbourhood well above the noise: the paper's 5 mm needs ~15 mm.
    cyl = CylinderSettings(normal_radius_m=0.016 if noise == "paper" else 0.006)
    trunc = 0.015 if noise == "paper" else None
    t0 = time.perf_counter()
    frames = offset_frames(ingest_frames(ws / "ingest"))
    cloud: Any
    if method in ("tsdf_range", "tsdf"):
        options = baselines.BaselineSettings(voxel_m=cyl.voxel_m, tsdf_trunc_m=trunc)
        cloud = baselines.tsdf(frames, camera, options, range_filter=method == "tsdf_range")
    else:
        if method in CYLINDER_VARIANTS:
            method, cyl = "cylinder", dataclasses.replace(cyl, **CYLINDER_VARIANTS[method])  # type: ignore[arg-type]
        cloud = merge_frames(frames, camera, MergeSettings(method, cyl))  # type: ignore[arg-type]
    seconds = time.perf_counter() - t0
    cloud.points = cloud.points - GRID_OFFSET_M
    return cloud, seconds


def accuracy_rows(frames: int, kept: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Accuracy of every method on every scan; rows of ``kept`` for the baselines where it has them."""
    from cellscan.recordings.geometry import scoring, surface
    from cellscan.recordings.sim.truth import read_truth_poses, truth_dir
    from cellscan.stages.merge.source import read_camera

    rows = []
    kept_rows = {(r["scene"], r["noise"], r["method"], r["frames"]): r for r in kept or ()}
    for scene, noise in ACCURACY_SCANS:
        ws = scan(scene, noise, 848, 480, frames)
        recording = ws.with_suffix("")
        import open3d as o3d

        truth = surface.Surface(o3d.io.read_triangle_mesh(truth_dir(recording) / "scene.ply"))
        camera, _ = read_camera(ws / "ingest")
        _, poses = read_truth_poses(recording)
        observable = scoring.observable_surface(
            truth, poses, camera, 0.30, 0.45, samples=1_000_000, stride=10
        )
        for method in METHODS:
            old = kept_rows.get((scene, noise, method, frames))
            if old and method not in CYLINDER_VARIANTS:
                rows.append(old)
                continue
            cloud, seconds = merged(ws, method, noise)
            acc = scoring.accuracy_in_range(cloud.points, truth, poses, camera, 0.30, 0.45)
            row = {
                "scene": scene,
                "noise": noise,
                "method": method,
                "frames": frames,
                "points": len(cloud.points),
                **{k[:-2] + "_mm": round(v * 1e3, 4) for k, v in acc.items() if k.endswith("_m")},
                "in_range_share": round(acc["in_range_share"], 4),
                "coverage": round(scoring.coverage(cloud.points, observable), 4),
                "fps": round(frames / seconds, 1),
            }
            if method.startswith("cylinder"):
                row.update(honesty(cloud, truth))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    return rows


def honesty(cloud: Any, mesh: Any) -> dict[str, Any]:
    """Share of points within their predicted 95 % bound (omega 0: the simulation has no kinematic
    error; and the paper's omega 0.7 mm), and the error against n."""
    from cellscan.recordings.geometry import scoring, surface

    error = surface.surface_distances(cloud.points, mesh)
    ok = np.isfinite(cloud.bound95)
    bound0 = cloud.bound95[ok] - 0.0007  # the merge adds omega = 0.7 mm by default
    return {
        "within_bound95_omega0": round(scoring.uncertainty_honesty(error[ok], bound0), 4),
        "within_bound95_omega0.7mm": round(scoring.uncertainty_honesty(error[ok], cloud.bound95[ok]), 4),
        "error_vs_n": [
            [float(a), float(b) * 1e3, int(c)]
            for a, b, c in scoring.error_vs_n(error[ok], cloud.n[ok], bins=10)
        ],
    }


CHILD = """
import sys, time, numpy as np, dataclasses
from pathlib import Path
from cellscan.stages.merge import MergeSettings, CylinderSettings, merge_frames, baselines
from cellscan.stages.merge.source import ingest_frames, read_camera
ws, method, repeat = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
camera, _ = read_camera(ws)
span = None
def frames():
    global span
    stamps = []
    for r in range(repeat):
        for f in ingest_frames(ws):
            stamps.append(f.stamp_ns)
            offset = 0 if span is None else r * span
            yield dataclasses.replace(f, stamp_ns=f.stamp_ns + offset)
        if span is None:
            span = stamps[-1] - stamps[0] + 33_333_333
# Warm up (numba compiles or loads its cache on the first call), outside the timing.
merge_frames(iter([next(ingest_frames(ws))] * 2), camera, MergeSettings("cylinder"))
t0 = time.perf_counter()
if method == "tsdf_range":
    cloud = baselines.tsdf(frames(), camera, baselines.BaselineSettings(), range_filter=True)
    n = cloud.frames
else:
    variant = {"cylinder_full": {"neighbours": "cylinder"}, "cylinder_point": {"gate": "point"}}.get(method, {})
    settings = MergeSettings("tsdf" if method == "tsdf" else "cylinder", CylinderSettings(**variant))
    cloud = merge_frames(frames(), camera, settings)
    n = cloud.counts["frames"]
dt = time.perf_counter() - t0
print(n, dt, int(open('/proc/self/status').read().split('VmHWM:')[1].split()[0]), len(cloud.points))
"""


def child(ws: Path, method: str, repeat: int = 1) -> dict[str, float]:
    """Merge in a fresh interpreter: frames, fps, peak RSS (MiB, the child's own VmHWM), points."""
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(ws / "ingest"), method, str(repeat)],
        check=True,
        capture_output=True,
        text=True,
    )
    frames, seconds, rss, points = out.stdout.split()
    return {
        "frames": int(frames),
        "fps": round(int(frames) / float(seconds), 1),
        "peak_rss_mib": round(int(rss) / 1024, 1),
        "points": int(points),
    }


SPEED_METHODS = ("cylinder", "cylinder_point", "cylinder_full", "tsdf", "tsdf_range")
SPEED_RUNS = 3  # this shared machine's speed drifts by 20-30 % within minutes: median of interleaved runs


def speed_rows(frames: int) -> list[dict[str, Any]]:
    """Frames per second of the cylinder merge and TSDF on the same frames, two resolutions.

    Each method runs SPEED_RUNS times, the methods interleaved so that a slow spell of the machine
    hits them all; the row holds the run with the median fps and every run's fps.
    """
    rows = []
    for width, height in ((848, 480), (1280, 720)):
        ws = scan("part_a", "d415", width, height, frames)
        result: dict[str, Any] = {"resolution": f"{width}x{height}", "frames": frames}
        runs: dict[str, list[dict[str, float]]] = {m: [] for m in SPEED_METHODS}
        for _ in range(SPEED_RUNS):
            for method in SPEED_METHODS:
                runs[method].append(child(ws, method))
        for method, each in runs.items():
            ordered = sorted(each, key=lambda r: r["fps"])
            result[method] = {**ordered[len(ordered) // 2], "fps_runs": [r["fps"] for r in each]}
        # The same frames fed 9 times (as the memory rows): once the surface has its voxels, a round
        # that adds none is not run again. An optimistic figure for a long scan of new surface.
        result["cylinder_2700_frames"] = child(ws, "cylinder", 9)
        result["cylinder_over_tsdf"] = round(result["cylinder"]["fps"] / result["tsdf"]["fps"], 2)
        result["cylinder_point_over_tsdf"] = round(result["cylinder_point"]["fps"] / result["tsdf"]["fps"], 2)
        result["cylinder_full_over_tsdf"] = round(result["cylinder_full"]["fps"] / result["tsdf"]["fps"], 2)
        result["cylinder_over_tsdf_range"] = round(result["cylinder"]["fps"] / result["tsdf_range"]["fps"], 2)
        rows.append(result)
        print(json.dumps(result), file=sys.stderr)
    return rows


def memory_rows(frames: int) -> list[dict[str, Any]]:
    """Peak RSS of the cylinder merge for 1x, 3x and 9x the frames of one scan."""
    ws = scan("part_a", "d415", 848, 480, frames)
    return [{"repeat": r, **child(ws, "cylinder", r)} for r in (1, 3, 9)]


def loglog_svg(points: list[list[float]], path: Path, noise: str) -> None:
    """A small log-log plot of median error against n, with the 1/sqrt(n) slope for reference."""
    from cellscan.reports.figures import loglog_svg as plot

    label = {"d415": "D415 noise", "paper": "sigma = 5 mm"}[noise]
    plot(
        points,
        path,
        "observations n per point",
        "median |error| (mm)",
        f"merged error against n (part A, {label})",
    )


def main() -> None:
    """Run the benchmark and write the results file."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--keep-accuracy", action="store_true", help="Reuse the accuracy rows of --out.")
    parser.add_argument("--keep-speed", action="store_true", help="Reuse the speed and memory rows of --out.")
    parser.add_argument(
        "--keep-baselines",
        action="store_true",
        help="Reuse the baselines' accuracy rows of --out (TSDF, append), for a change to the cylinder merge alone.",
    )
    args = parser.parse_args()
    result: dict[str, Any] = {
        "benchmark": "merge: accuracy, speed, memory, uncertainty honesty (cylinder merge vs Open3D TSDF)",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "measured": machine_info(
            args.out, [f"--keep-{k}" for k in ("accuracy", "baselines", "speed") if vars(args)[f"keep_{k}"]]
        ),
        "voxel_m": 0.002,
    }
    if args.keep_accuracy and args.out.exists():
        result["accuracy"] = json.loads(args.out.read_text())["accuracy"]
    else:
        kept = (
            json.loads(args.out.read_text())["accuracy"]
            if args.keep_baselines and args.out.exists()
            else None
        )
        result["accuracy"] = accuracy_rows(args.frames, kept)
    if args.keep_speed and args.out.exists():
        previous = json.loads(args.out.read_text())
        result["speed"], result["memory"] = previous["speed"], previous["memory"]
    else:
        result["speed"] = speed_rows(args.frames)
        result["memory"] = memory_rows(args.frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for noise, name in (("d415", "merge_error_vs_n.svg"), ("paper", "merge_error_vs_n_paper.svg")):
        row = next(
            r
            for r in result["accuracy"]
            if r["scene"] == "part_a" and r["noise"] == noise and r["method"] == "cylinder"
        )
        loglog_svg(row["error_vs_n"], args.out.with_name(name), noise)
    print(json.dumps({k: v for k, v in result.items() if k != "accuracy"}, indent=1))


if __name__ == "__main__":
    main()
