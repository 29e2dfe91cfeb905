"""The artefact store: content hashes, manifests and atomic stage folders in a workspace.

A run lives in a workspace folder ``WS``; stage ``s`` owns ``WS/s/``. A stage writes into a temporary
sibling folder and the finished folder is renamed into place, so an interrupted or failed stage never
leaves a half-written artefact where a later stage (or a person) would read it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from cellscan.pipeline.errors import WorkspaceError

MANIFEST = "manifest.json"
CHUNK = 1 << 20


def sha256_file(path: Path) -> str:
    """Return the hex sha256 of a file's content."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(CHUNK):
            digest.update(block)
    return digest.hexdigest()


def sha256_tree(path: Path) -> str:
    """Return the sha256 of a file, or of a folder's files (names and contents, sorted)."""
    if path.is_file():
        return sha256_file(path)
    digest = hashlib.sha256()
    for child in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(child.relative_to(path).as_posix().encode() + b"\0")
        digest.update(sha256_file(child).encode())
    return digest.hexdigest()


def read_manifest(stage_dir: Path) -> dict[str, Any] | None:
    """Return a stage folder's manifest, or None if it has none (or an unreadable one)."""
    try:
        data = json.loads((stage_dir / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def require_manifest(ws: Path, stage: str) -> dict[str, Any]:
    """Return the manifest of an upstream stage that must have run.

    Raises:
        WorkspaceError: The stage has not run in this workspace.
    """
    manifest = read_manifest(ws / stage)
    if manifest is None:
        raise WorkspaceError(f"{ws / stage}: no {MANIFEST}; run `cellscan {stage}` into this workspace first")
    return manifest


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temporary name, then rename)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


@contextmanager
def stage_folder(ws: Path, stage: str) -> Iterator[Path]:
    """Yield a fresh temporary folder; on success it replaces ``WS/<stage>``, on failure it is removed."""
    ws.mkdir(parents=True, exist_ok=True)
    tmp = ws / f".{stage}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:  # KeyboardInterrupt too: never leave the half-written folder behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    final, old = ws / stage, ws / f".{stage}.old-{os.getpid()}"
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def describe_outputs(stage_dir: Path, names: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Return {name: {sha256, bytes}} for a stage's output files.

    Raises:
        WorkspaceError: An output the stage declares is missing.
    """
    out = {}
    for name in names:
        path = stage_dir / name
        if not path.is_file():
            raise WorkspaceError(f"{path}: the stage did not write this declared output")
        out[name] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
    return out
