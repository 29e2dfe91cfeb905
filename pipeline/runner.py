"""Run a stage of the DAG in a workspace: skip it when nothing changed, else run it atomically."""

from __future__ import annotations

import functools
import hashlib
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path
from typing import Any

from cellscan.pipeline.artefacts import (
    MANIFEST,
    clean_orphans,
    describe_outputs,
    read_manifest,
    require_manifest,
    sha256_tree,
    stage_folder,
    verify_outputs,
    workspace_lock,
    write_json,
)
from cellscan.pipeline.dag import STAGES, Settings, Stage, StageCall, order, required
from cellscan.pipeline.errors import PipelineError, WorkspaceError

log = logging.getLogger("cellscan")
PACKAGES = ("pipeline", "stages", "recordings", "reports")
"""The source folders whose code :func:`code_sha256` covers."""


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


@functools.cache
def code_sha256() -> str:
    """The sha256 of cellscan's Python sources, so an artefact made by other code is never fresh.

    The package version alone does not change between commits, so a stage whose code changed would
    be skipped with the artefacts of the old code.
    """
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent  # the folder holding pipeline/, stages/, ...
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _upstream(ws: Path, stage: Stage) -> dict[str, dict[str, Any]]:
    """Manifests of the upstream stages: every required one (or an error), the optional ones that ran.

    Raises:
        WorkspaceError: A required stage has not run, or an artefact it read changed since it was written.
    """
    manifests = {name: require_manifest(ws, STAGES[name].directory) for name in stage.upstream}
    for name in stage.optional:
        manifest = read_manifest(ws / STAGES[name].directory)
        if manifest is not None:
            manifests[name] = manifest
    for name, manifest in manifests.items():
        folder = ws / STAGES[name].directory
        changed = verify_outputs(folder, manifest)
        if changed:
            raise WorkspaceError(
                f"{folder / changed[0]}: differs from what `cellscan {manifest.get('stage', name)}` wrote "
                f"(sha256 in {folder / MANIFEST}); rerun that stage with --force"
            )
    return manifests


def _inputs(sources: dict[str, Path], manifests: dict[str, dict[str, Any]]) -> dict[str, Any]:
    inputs: dict[str, Any] = {
        name: {"path": str(path), "sha256": sha256_tree(path)} for name, path in sorted(sources.items())
    }
    for name, manifest in manifests.items():
        inputs[name] = {"outputs": {k: v["sha256"] for k, v in manifest["outputs"].items()}}
    return inputs


def _fingerprint(manifest: dict[str, Any]) -> Any:
    """What decides whether a stage must rerun: code version, parameters, input contents."""
    inputs = {
        k: {kk: vv for kk, vv in v.items() if kk != "path"} for k, v in manifest.get("inputs", {}).items()
    }
    code = manifest.get("cellscan_version"), manifest.get("code_sha256")
    return code, manifest.get("parameters"), inputs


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
    with workspace_lock(ws):
        for line in clean_orphans(ws):
            log.info("%s: %s (left by an interrupted run)", name, line)
        return _run_locked(ws, name, settings, sources, force, progress)


def _run_locked(
    ws: Path,
    name: str,
    settings: Settings,
    sources: dict[str, Path],
    force: bool,
    progress: Callable[[int, int], None] | None,
) -> StageRun:
    stage = STAGES[name]
    manifests = _upstream(ws, stage)
    planned = {
        "stage": name,
        "cellscan_version": cellscan_version(),
        "code_sha256": code_sha256(),
        "parameters": settings.to_params(),
        "inputs": _inputs(sources, manifests),
    }
    folder = stage.directory
    existing = read_manifest(ws / folder)
    if (
        not force
        and existing
        and existing.get("stage") == name
        and _fingerprint(existing) == _fingerprint(planned)
        and not verify_outputs(ws / folder, existing)
    ):
        log.debug("%s: up to date, skipped", name)
        return StageRun(name, True, existing)
    started, t0 = datetime.now(UTC), time.perf_counter()
    with stage_folder(ws, folder) as out:
        folders = {up: ws / STAGES[up].directory for up in manifests}
        result = stage.call(StageCall(out, settings, sources, folders, manifests, progress))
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


def run_pipeline(
    ws: Path,
    target: str,
    settings: Mapping[str, Settings],
    sources: dict[str, Path],
    *,
    force: bool = False,
    progress: Callable[[str], Callable[[int, int], None] | None] | None = None,
    done: Callable[[StageRun], None] | None = None,
) -> list[StageRun]:
    """Run every stage ``target`` needs, in dependency order (:func:`~cellscan.pipeline.dag.order`).

    Args:
        ws: Workspace folder.
        target: The last stage to run.
        settings: Settings by stage name; a stage missing here runs with its defaults.
        sources: External inputs by name, for every stage that declares them.
        force: Rerun every stage even when up to date.
        progress: Given a stage name, the (done, total) callback for its long loops.
        done: Called with each stage's outcome as soon as it has run (or been skipped).

    Returns:
        Each stage's outcome, in the order run.

    A stage that only an optional link brings in (calibrate, for merge) runs when its inputs are given
    and is left out otherwise; the stages after it then read its folder if an earlier run left one.

    Raises:
        PipelineError: A stage needs an external input that ``sources`` lacks.
    """
    needed = required(target)
    names = [n for n in order(target) if n in needed or all(s in sources for s in STAGES[n].sources)]
    for name in names:
        missing = [s for s in STAGES[name].sources if s not in sources]
        if missing:
            raise PipelineError(f"stage {name!r} needs the input {', '.join(missing)}")
    runs = []
    with workspace_lock(ws):
        for name in names:
            stage = STAGES[name]
            run = run_stage(
                ws,
                name,
                settings.get(name) or stage.defaults(),
                {s: sources[s] for s in stage.sources},
                force=force,
                progress=progress(name) if progress else None,
            )
            runs.append(run)
            if done is not None:
                done(run)
    return runs
