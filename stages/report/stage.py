"""The report stage: ``WS/merge/cloud.ply`` against the reference, into deviation artefacts.

Writes ``deviation.parquet`` (per point: position, deviation, whether signed, no data, background, n
and the predicted uncertainty), ``deviation.ply`` (coloured by deviation) and ``summary.json`` (the
statistics, the pass/fail verdict, coverage, background, check points, sections, the inputs and the
stage timings). The cloud's background (support plane, outside the part's box) is set apart before any
statistic; the reference's units and pose are checked against the cloud first.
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
from cellscan.reports.html import ReportView, SectionView, render_report, transform_text
from cellscan.stages.report import background as bg
from cellscan.stages.report.deviation import (
    Reference,
    best_fit,
    deviations,
    load_reference,
    statistics,
)
from cellscan.stages.report.errors import ReportError
from cellscan.stages.report.inspection import CheckPoint, check_point_readings, parse_plane, section
from cellscan.stages.report.sanity import check_pose, check_units
from cellscan.stages.report.visibility import Coverage, coverage, read_viewpoints

STAGES_SHOWN = ("ingest", "merge")
"""Upstream stages whose settings and timings the report shows, in this order."""
DEFAULT_RANGE_M = (0.30, 0.45)
"""The acceptable range when the merge did not record one (the cylinder merge's default)."""
NO_DATA_GREY, BACKGROUND_GREY = 128, 176


@dataclass(frozen=True)
class ReportSettings:
    """Parameters of the report.

    Attributes:
        base_T_part: Where the reference sits in the robot base frame (row-major 4x4).
        tolerance_m: Acceptance band, +- metres.
        pass_share: The part passes when at least this share of its points is within tolerance.
        max_distance_m: Points farther from the reference are "no data": counted, not averaged in.
        best_fit: Also align the cloud to the reference (ICP) and report the error after best fit.
        keep_background: Compare every point: no support plane, no box around the reference.
        crop: ``xmin,ymin,zmin,xmax,ymax,zmax`` (base frame, m): points outside are background; it
            replaces the reference's box grown by ``max_distance_m``.
        support_threshold_m: Points within this distance of the support plane (and closer to it than
            to the reference) are background.
        check_points: ``(name, x, y, z)`` in the reference's frame (m): deviations read there.
        sections: Section planes, ``x=V`` or ``x,y,z,nx,ny,nz`` in the reference's frame (m).
    """

    base_T_part: tuple[float, ...] = tuple(np.eye(4).ravel().tolist())
    tolerance_m: float = 0.0005
    pass_share: float = 0.99
    max_distance_m: float = 0.005
    best_fit: bool = False
    keep_background: bool = False
    crop: tuple[float, ...] | None = None
    support_threshold_m: float = 0.001
    check_points: tuple[CheckPoint, ...] = ()
    sections: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.crop is not None and (
            len(self.crop) != 6 or any(lo >= hi for lo, hi in zip(self.crop[:3], self.crop[3:], strict=True))
        ):
            raise ReportError(f"crop: expected xmin,ymin,zmin,xmax,ymax,zmax with min < max, got {self.crop}")
        for text in self.sections:
            parse_plane(text, "section")

    def to_params(self) -> dict[str, Any]:
        """JSON-ready parameters for the manifest."""
        params = asdict(self)
        params["base_T_part"] = list(self.base_T_part)
        params["crop"] = None if self.crop is None else list(self.crop)
        params["check_points"] = [list(p) for p in self.check_points]
        params["sections"] = list(self.sections)
        return params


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


def _background(
    points: np.ndarray, deviation: np.ndarray, reference: Reference, settings: ReportSettings
) -> bg.Background:
    crop = None
    if settings.crop is not None:
        crop = (np.asarray(settings.crop[:3]), np.asarray(settings.crop[3:]))
    if settings.keep_background:
        none = np.zeros(len(points), dtype=bool)
        box = crop or bg.reference_box(np.vstack([points, reference.points]), 0.0)
        return bg.Background(~bg.inside(points, box), none, None, box)
    return bg.separate(
        points, deviation, reference.points, settings.max_distance_m, settings.support_threshold_m, crop
    )


def _range(provenance: Mapping[str, Mapping[str, Any]]) -> tuple[float, float]:
    params = provenance.get("merge", {}).get("parameters", {})
    return (
        float(params.get("min_range_m", DEFAULT_RANGE_M[0])),
        float(params.get("max_range_m", DEFAULT_RANGE_M[1])),
    )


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
        ingest_dir: The ingest stage's folder, when the cloud came from one (``poses.parquet`` and
            ``camera.parquet``: the hand-eye the report shows and the poses of the visible coverage).
        provenance: The upstream stages' manifests by stage name (settings, timings, inputs), shown
            in the report.

    Raises:
        ReportError: No cloud, a bad reference, a reference in the wrong unit or place, or no point
            within ``max_distance_m``.
    """
    provenance = provenance or {}
    cloud_path = merge_dir / "cloud.ply"
    if not cloud_path.is_file():
        raise ReportError(f"{cloud_path}: missing; run `cellscan merge` into this workspace first")
    cloud = read_ply(cloud_path)
    points = np.column_stack([cloud["x"], cloud["y"], cloud["z"]])
    if not len(points):
        raise ReportError(f"{cloud_path}: holds no point")
    base_T_part = np.asarray(settings.base_T_part, dtype=np.float64).reshape(4, 4)
    reference = load_reference(reference_path, base_T_part)
    check_units(reference_path, reference.points, points)
    deviation, signed = deviations(points, reference)
    check_pose(reference_path, reference.points, points, deviation, base_T_part, settings.max_distance_m)
    background = _background(points, deviation, reference, settings)
    part = ~background.mask
    kept = part & (np.abs(deviation) <= settings.max_distance_m)
    if not kept.any():
        raise ReportError(
            f"{reference_path}: no point of {cloud_path} lies within "
            f"{settings.max_distance_m * 1e3:.1f} mm of the "
            "reference; check the part pose"
        )
    viewpoints = None
    if ingest_dir is not None:
        viewpoints = read_viewpoints(ingest_dir, *_range(provenance))
    cover = coverage(points[kept], reference.mesh, reference.points, background.plane, viewpoints)
    checks = check_point_readings(settings.check_points, base_T_part, points[kept], deviation[kept])
    sections = [
        section(
            parse_plane(text, "section"),
            text,
            base_T_part,
            reference.points,
            None if reference.mesh is None else np.asarray(reference.mesh.triangles),
            points[kept],
            deviation[kept],
        )
        for text in settings.sections
    ]
    summary: dict[str, Any] = {
        "points": int(kept.sum()),
        "no_data": int((part & ~kept).sum()),
        "frames": int(provenance.get("merge", {}).get("counts", {}).get("frames", 0)),
        **_verdict(statistics(deviation[kept], settings.tolerance_m), settings),
        **_coverage_summary(cover),
        "background": _background_summary(background, settings),
        "signed": signed,
        "reference": {"path": str(reference_path), "kind": reference.kind},
        "base_T_part": list(settings.base_T_part),
        "tolerance_mm": settings.tolerance_m * 1e3,
        "max_distance_mm": settings.max_distance_m * 1e3,
        "timings_s": _timings(provenance),
        "check_points": checks,
        "sections": [_section_summary(s, settings.tolerance_m) for s in sections],
    }
    if settings.best_fit:
        summary["best_fit"] = _best_fit(points[kept], reference, settings)
    summary["pass_share"] = settings.pass_share
    rgb = _write(out_dir, points, cloud, deviation, kept, background.mask, signed, settings)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    nan = np.full(len(points), np.nan)
    view = ReportView(
        points=points,
        deviation=deviation,
        kept=kept,
        background=background.mask,
        rgb=rgb,
        uncertainty=cloud.get("uncertainty", nan).astype(np.float64),
        bound95=cloud.get("bound95", nan).astype(np.float64),
        samples=cover.samples,
        covered=cover.covered,
        visible=cover.visible,
        check_points=checks,
        sections=[SectionView(s.label, s.nominal, s.measured, s.deviation) for s in sections],
    )
    render_report(out_dir / "report.html", summary, view, _inputs(provenance, ingest_dir, settings))
    result = ReportSummary(
        counts={k: v for k, v in summary.items() if not isinstance(v, dict | list)}
        | {f"background_{k}": v for k, v in summary["background"].items() if isinstance(v, int)}
    )
    if summary["no_data"]:
        result.warnings.append(
            f"{summary['no_data']} points lie more than {settings.max_distance_m * 1e3:.1f} mm "
            "from the reference: counted as no data, not averaged in"
        )
    if not settings.keep_background and background.plane is None:
        result.notes.append("no support plane found under the reference: only the box set background apart")
    if viewpoints is None:
        result.notes.append("no camera poses: coverage of the visible surface is not computed")
    return result


def _coverage_summary(cover: Coverage) -> dict[str, Any]:
    return {
        "coverage": cover.surface,
        "coverage_visible": cover.of_visible,
        "visible_surface": cover.visible_share,
    }


def _background_summary(background: bg.Background, settings: ReportSettings) -> dict[str, Any]:
    plane = background.plane
    return {
        "removed": int(background.mask.sum()),
        "outside_box": int(background.outside_box.sum()),
        "support": int(background.support.sum()),
        "support_plane": None if plane is None else [*plane.normal.tolist(), plane.offset],
        "box_mm": [[float(v) * 1e3 for v in corner] for corner in background.box],
        "mode": "kept" if settings.keep_background else "crop" if settings.crop else "reference box",
    }


def _section_summary(s: Any, tolerance_m: float) -> dict[str, Any]:
    magnitude = np.abs(s.deviation)
    return {
        "plane": s.label,
        "points": len(s.deviation),
        "max_mm": float(magnitude.max() * 1e3) if len(magnitude) else None,
        "mean_abs_mm": float(magnitude.mean() * 1e3) if len(magnitude) else None,
        "within_tolerance": float(np.mean(magnitude <= tolerance_m)) if len(magnitude) else None,
    }


def _inputs(
    provenance: Mapping[str, Mapping[str, Any]], ingest_dir: Path | None, settings: ReportSettings
) -> dict[str, Any]:
    """What the report was made from: recording, calibration, part pose, stage settings and timings."""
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
        flange_T_camera = json.loads(meta.get(b"flange_T_camera", b"null").decode())
        out["flange_T_camera"] = (
            transform_text(np.asarray(flange_T_camera)) if flange_T_camera else "none (no hand-eye)"
        )
    out["base_T_part (part pose)"] = transform_text(np.asarray(settings.base_T_part))
    out["report settings"] = {
        k: v for k, v in settings.to_params().items() if k not in ("base_T_part", "check_points")
    }
    return out


def _best_fit(points: np.ndarray, reference: Reference, settings: ReportSettings) -> dict[str, Any]:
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
    background: np.ndarray,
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
            "no_data": pa.array(~kept & ~background),
            "background": pa.array(background),
            "n": n,
            "uncertainty_m": uncertainty.astype(np.float64),
        }
    )
    tmp = out_dir / ".deviation.parquet.tmp"
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(out_dir / "deviation.parquet")
    rgb = colours(np.where(kept, deviation, 0.0), 2 * settings.tolerance_m)
    rgb[~kept] = NO_DATA_GREY
    rgb[background] = BACKGROUND_GREY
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
            f"+{2 * settings.tolerance_m * 1e3:.3f} mm, grey {NO_DATA_GREY} no data, "
            f"light grey {BACKGROUND_GREY} background (support, outside the part's box)"
        ],
    )
    return rgb
