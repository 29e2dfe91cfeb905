"""The stage wiring of the DAG: names, upstream stages, outputs and how each is called.

The algorithms live in :mod:`cellscan.stages` as plain functions; this module only says how the runner
calls them. Later stages (calibrate, plan, capture, merge, report) join this table.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from cellscan.stages import ingest, merge, report


class StageResult(Protocol):
    """What a stage function returns: counts for the manifest and messages for the user."""

    counts: dict[str, Any]
    warnings: list[str]
    notes: list[str]


class Settings(Protocol):
    """A stage's typed parameters."""

    def to_params(self) -> dict[str, Any]:
        """Return the JSON-ready parameters recorded in the manifest."""
        ...


@dataclass(frozen=True)
class StageCall:
    """Everything a stage function receives from the runner."""

    ws: Path
    out_dir: Path
    settings: Any
    sources: dict[str, Path]
    progress: Callable[[int, int], None] | None


@dataclass(frozen=True)
class Stage:
    """One node of the DAG.

    Attributes:
        name: Stage name, also its folder in the workspace and its CLI command.
        summary: One line for ``--help`` and logs.
        sources: Names of the external inputs it reads (files outside the workspace).
        upstream: Stages whose artefacts it reads.
        outputs: Files it writes into ``WS/<name>/`` besides the manifest.
        call: Adapter from a :class:`StageCall` to the stage function.
        folder: Its folder in the workspace (default: its name).
    """

    name: str
    summary: str
    sources: tuple[str, ...]
    upstream: tuple[str, ...]
    outputs: tuple[str, ...]
    call: Callable[[StageCall], StageResult]
    folder: str = ""

    @property
    def directory(self) -> str:
        """The stage's folder name in the workspace."""
        return self.folder or self.name


def _ingest(c: StageCall) -> StageResult:
    return ingest.ingest(c.sources["recording"], c.settings, c.out_dir, c.progress)


def _merge(c: StageCall) -> StageResult:
    return merge.merge(c.ws / "ingest", c.settings, c.out_dir, c.progress)


def _merge_follow(c: StageCall) -> StageResult:
    return merge.merge_follow(c.sources["recording"], c.settings, c.out_dir)


def _report(c: StageCall) -> StageResult:
    return report.report(c.ws, c.sources["reference"], c.settings, c.out_dir)


STAGES: dict[str, Stage] = {
    "ingest": Stage(
        name="ingest",
        summary="read a recording into frames, camera, joints and poses artefacts",
        sources=("recording",),
        upstream=(),
        outputs=ingest.OUTPUTS,
        call=_ingest,
    ),
    "merge": Stage(
        name="merge",
        summary="merge the posed frames into one cloud with per-point uncertainty",
        sources=(),
        upstream=("ingest",),
        outputs=merge.OUTPUTS,
        call=_merge,
    ),
    "merge-follow": Stage(
        name="merge-follow",
        summary="merge a recording while the replay driver plays it (streaming)",
        sources=("recording",),
        upstream=(),
        outputs=merge.OUTPUTS,
        call=_merge_follow,
        folder="merge",
    ),
    "report": Stage(
        name="report",
        summary="deviation of the merged cloud from the reference",
        sources=("reference",),
        upstream=("merge",),
        outputs=report.OUTPUTS,
        call=_report,
    ),
}
