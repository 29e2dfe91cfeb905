"""Run a stage of the DAG in a workspace: skip it when nothing changed, else run it atomically."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path
from typing import Any

from cellscan.pipeline.artefacts import (
    MANIFEST,
    describe_outputs,
    read_manifest,
    require_manifest,
    sha256_tree,
    stage_folder,
    write_json,
)
from cellscan.pipeline.dag import STAGES, Settings, StageCall

log = logging.getLogger("cellscan")


@dataclass(frozen=True)
class StageRun:
    """The outcome of :func:`run_stage`.

    Attributes:
        stage: Stage name.
        skipped: True when the stage was up to date and not rerun.
        manifest: The stage's manifest (new or existing).
    """

    stage: str
    skipped: bool
    manifest: dict[str, Any]


def cellscan_version() -> str:
    """Return the installed cellscan version."""
    return version("cellscan")


def _inputs(ws: Path, upstream: tuple[str, ...], sources: dict[str, Path]) -> dict[str, Any]:
    inputs: dict[str, Any] = {
        name: {"path": str(path), "sha256": sha256_tree(path)} for name, path in sorted(sources.items())
    }
    for name in upstream:
        manifest = require_manifest(ws, name)
        inputs[name] = {"outputs": {k: v["sha256"] for k, v in manifest["outputs"].items()}}
    return inputs


def _fingerprint(manifest: dict[str, Any]) -> Any:
    """What decides whether a stage must rerun: code version, parameters, input contents."""
    inputs = {
        k: {kk: vv for kk, vv in v.items() if kk != "path"} for k, v in manifest.get("inputs", {}).items()
    }
    return manifest.get("cellscan_version"), manifest.get("parameters"), inputs


def _intact(stage_dir: Path, manifest: dict[str, Any]) -> bool:
    outputs = manifest.get("outputs", {})
    return all(
        (stage_dir / n).is_file() and (stage_dir / n).stat().st_size == o["bytes"] for n, o in outputs.items()
    )


def run_stage(
    ws: Path,
    name: str,
    settings: Settings,
    sources: dict[str, Path],
    *,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> StageRun:
    """Run stage ``name`` into workspace ``ws`` unless its inputs and parameters are unchanged.

    Args:
        ws: Workspace folder (created if missing).
        name: Stage name in :data:`~cellscan.pipeline.dag.STAGES`.
        settings: The stage's typed settings.
        sources: External inputs by name (e.g. ``{"recording": path}``).
        force: Rerun even when up to date.
        progress: Callback (done, total) for long loops.

    Returns:
        Whether it ran, and its manifest.
    """
    stage = STAGES[name]
    planned = {
        "stage": name,
        "cellscan_version": cellscan_version(),
        "parameters": settings.to_params(),
        "inputs": _inputs(ws, stage.upstream, sources),
    }
    folder = stage.directory
    existing = read_manifest(ws / folder)
    if (
        not force
        and existing
        and existing.get("stage") == name
        and _fingerprint(existing) == _fingerprint(planned)
        and _intact(ws / folder, existing)
    ):
        log.debug("%s: up to date, skipped", name)
        return StageRun(name, True, existing)
    started, t0 = datetime.now(UTC), time.perf_counter()
    with stage_folder(ws, folder) as out:
        result = stage.call(StageCall(ws, out, settings, sources, progress))
        manifest = {
            **planned,
            "outputs": describe_outputs(out, stage.outputs),
            "started": started.isoformat(timespec="seconds"),
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "seconds": round(time.perf_counter() - t0, 3),
            "counts": result.counts,
            "warnings": result.warnings,
            "notes": result.notes,
        }
        write_json(out / MANIFEST, manifest)
    return StageRun(name, False, manifest)
