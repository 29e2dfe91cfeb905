"""The report stage: ``WS/merge/cloud.ply`` against the reference, into deviation artefacts.

Writes ``deviation.parquet`` (per point: position, deviation, whether signed, n and the predicted
uncertainty), ``deviation.ply`` (coloured by deviation) and ``summary.json`` (the statistics, the
pass/fail verdict, coverage, the inputs and the stage timings).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cellscan.recordings.geometry.ply import read_ply, write_ply
from cellscan.reports.figures import colours
from cellscan.reports.html import render_report
from cellscan.stages.report.deviation import (
    best_fit,
    deviations,
    load_reference,
    reference_coverage,
    statistics,
)
from cellscan.stages.report.errors import ReportError

STAGES_SHOWN = ("ingest", "merge")
"""Upstream stages whose settings and timings the report shows, in this order."""


@dataclass(frozen=True)
class ReportSettings:
    """Parameters of the report.

    Attributes:
        base_T_part: Where the reference sits in the robot base frame (row-major 4x4).
        tolerance_m: Acceptance band, +- metres.
        pass_share: The part passes when at least this share of its points is within tolerance.
        max_distance_m: Points farther from the reference are "no data": counted, not averaged in.
        best_fit: Also align the cloud to the reference (ICP) and report the error after best fit.
    """

    base_T_part: tuple[float, ...] = tuple(np.eye(4).ravel().tolist())
    tolerance_m: float = 0.0005
    pass_share: float = 0.99
    max_distance_m: float = 0.005
    best_fit: bool = False

    def to_params(self) -> dict[str, Any]:
        """JSON-ready parameters for the manifest."""
        return {**asdict(self), "base_T_part": list(self.base_T_part)}


@dataclass
class ReportSummary:
    """What the report found."""

    counts: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _verdict(stats: dict[str, float], settings: ReportSettings) -> dict[str, Any]:
    return {**stats, "pass": bool(stats["within_tolerance"] >= settings.pass_share)}


def _timings(provenance: Mapping[str, Mapping[str, Any]]) -> dict[str, float]:
    return {
        stage: float(provenance[stage].get("seconds", 0.0)) for stage in STAGES_SHOWN if stage in provenance
    }


def report(
    merge_dir: Path,
    reference_path: Path,
    settings: ReportSettings,
    out_dir: Path,
    *,
    ingest_dir: Path | None = None,
    provenance: Mapping[str, Mapping[str, Any]] | None = None,
) -> ReportSummary:
    """Compare the merged cloud with the reference and write the report artefacts.

    Args:
        merge_dir: The merge stage's folder (``cloud.ply``).
        reference_path: CAD mesh or reference cloud.
        settings: Report parameters.
        out_dir: Where the artefacts go.
        ingest_dir: The ingest stage's folder, when the cloud came from one (``poses.parquet``: the
            hand-eye the report shows).
        provenance: The upstream stages' manifests by stage name (settings, timings, inputs), shown
            in the report.

    Raises:
        ReportError: No cloud, a bad reference, or no point within ``max_distance_m``.
    """
    provenance = provenance or {}
    cloud_path = merge_dir / "cloud.ply"
    if not cloud_path.is_file():
        raise ReportError(f"{cloud_path}: missing; run `cellscan merge` into this workspace first")
    cloud = read_ply(cloud_path)
    points = np.column_stack([cloud["x"], cloud["y"], cloud["z"]])
    reference = load_reference(
        reference_path, np.asarray(settings.base_T_part, dtype=np.float64).reshape(4, 4)
    )
    deviation, signed = deviations(points, reference)
    kept = np.abs(deviation) <= settings.max_distance_m
    if not kept.any():
        raise ReportError(
            f"{reference_path}: no point of {cloud_path} lies within "
            f"{settings.max_distance_m * 1e3:.1f} mm of the "
            "reference; check the part pose"
        )
    summary: dict[str, Any] = {
        "points": int(kept.sum()),
        "no_data": int((~kept).sum()),
        "frames": int(provenance.get("merge", {}).get("counts", {}).get("frames", 0)),
        **_verdict(statistics(deviation[kept], settings.tolerance_m), settings),
        "coverage": reference_coverage(points[kept], reference),
        "signed": signed,
        "reference": {"path": str(reference_path), "kind": reference.kind},
        "tolerance_mm": settings.tolerance_m * 1e3,
        "max_distance_mm": settings.max_distance_m * 1e3,
        "timings_s": _timings(provenance),
    }
    if settings.best_fit:
        summary["best_fit"] = _best_fit(points[kept], reference, settings)
    summary["pass_share"] = settings.pass_share
    rgb = _write(out_dir, points, cloud, deviation, kept, signed, settings)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    nan = np.full(len(points), np.nan)
    render_report(
        out_dir / "report.html",
        summary,
        points,
        deviation,
        kept,
        rgb,
        cloud.get("uncertainty", nan).astype(np.float64),
        cloud.get("bound95", nan).astype(np.float64),
        _inputs(provenance, ingest_dir),
    )
    result = ReportSummary(counts={k: v for k, v in summary.items() if not isinstance(v, dict)})
    if summary["no_data"]:
        result.warnings.append(
            f"{summary['no_data']} points lie more than {settings.max_distance_m * 1e3:.1f} mm "
            "from the reference: "
            "counted as no data, not averaged in"
        )
    return result


def _inputs(provenance: Mapping[str, Mapping[str, Any]], ingest_dir: Path | None) -> dict[str, Any]:
    """What the report was made from: recording, calibration, cell settings, stage timings."""
    out: dict[str, Any] = {}
    for stage in STAGES_SHOWN:
        manifest = provenance.get(stage)
        if manifest is None:
            continue
        if stage == "ingest":
            recording = manifest["inputs"].get("recording", {})
            out["recording"] = f"{recording.get('path')} (sha256 {str(recording.get('sha256'))[:16]}…)"
            out["calibration (hand-eye)"] = str(manifest["counts"].get("hand_eye_source"))
            out["robot model"] = str(manifest["counts"].get("robot_model"))
        out[f"{stage} settings"] = manifest["parameters"]
        out[f"{stage} time"] = f"{manifest.get('seconds', 0):.2f} s ({manifest.get('finished', '')})"
    poses = ingest_dir / "poses.parquet" if ingest_dir is not None else None
    if poses is not None and poses.is_file():
        meta = pq.read_schema(poses).metadata or {}
        out["flange_T_camera"] = meta.get(b"flange_T_camera", b"null").decode()
    return out


def _best_fit(points: np.ndarray, reference: Any, settings: ReportSettings) -> dict[str, Any]:
    transform = best_fit(points, reference, settings.max_distance_m)
    moved = points @ transform[:3, :3].T + transform[:3, 3]
    after, _ = deviations(moved, reference)
    after = after[np.abs(after) <= settings.max_distance_m]
    return {
        "transform": transform.ravel().tolist(),
        **_verdict(statistics(after, settings.tolerance_m), settings),
    }


def _write(
    out_dir: Path,
    points: np.ndarray,
    cloud: dict[str, np.ndarray],
    deviation: np.ndarray,
    kept: np.ndarray,
    signed: bool,
    settings: ReportSettings,
) -> np.ndarray:
    n = cloud.get("n", np.zeros(len(points), np.int32))
    uncertainty = cloud.get("uncertainty", np.full(len(points), np.nan, np.float32))
    table = pa.table(
        {
            "x": points[:, 0],
            "y": points[:, 1],
            "z": points[:, 2],
            "deviation_m": deviation,
            "signed": pa.array(np.full(len(points), signed)),
            "no_data": pa.array(~kept),
            "n": n,
            "uncertainty_m": uncertainty.astype(np.float64),
        }
    )
    tmp = out_dir / ".deviation.parquet.tmp"
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(out_dir / "deviation.parquet")
    rgb = colours(np.where(kept, deviation, 0.0), 2 * settings.tolerance_m)
    rgb[~kept] = 128  # no data: grey
    write_ply(
        out_dir / "deviation.ply",
        {
            "x": points[:, 0],
            "y": points[:, 1],
            "z": points[:, 2],
            "red": rgb[:, 0],
            "green": rgb[:, 1],
            "blue": rgb[:, 2],
            "deviation": deviation.astype(np.float32),
        },
        [
            f"deviation colour map: blue -{2 * settings.tolerance_m * 1e3:.3f} mm .. white 0 .. red "
            f"+{2 * settings.tolerance_m * 1e3:.3f} mm, grey no data"
        ],
    )
    return rgb
