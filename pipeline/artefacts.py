"""The artefact store: content hashes, manifests and atomic stage folders in a workspace.

A run lives in a workspace folder ``WS``; stage ``s`` owns ``WS/s/``. A stage writes into a temporary
sibling folder and the finished folder is renamed into place, so an interrupted or failed stage never
leaves a half-written artefact where a later stage (or a person) would read it.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from cellscan.pipeline.errors import WorkspaceError

MANIFEST = "manifest.json"
CHUNK = 1 << 20
_TEMPORARY = re.compile(r"^\.(?P<stage>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)$")
_HELD: dict[str, tuple[int, int]] = {}
"""Workspace locks this process holds: real path -> (directory fd, depth), so nested runs re-enter."""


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
    tmp = ws / f".{stage}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        ws.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as exc:
        raise WorkspaceError(f"{ws}: cannot write the workspace ({exc.strerror or exc})") from exc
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


def verify_outputs(stage_dir: Path, manifest: dict[str, Any]) -> list[str]:
    """Names of the outputs that are missing or whose content differs from the manifest's sha256."""
    bad = []
    for name, out in manifest.get("outputs", {}).items():
        path = stage_dir / name
        size = path.stat().st_size if path.is_file() else None
        if size != out.get("bytes") or sha256_file(path) != out.get("sha256"):
            bad.append(name)
    return bad


def clean_orphans(ws: Path) -> list[str]:
    """Remove the temporary folders a killed stage left in ``ws``; return what was done.

    Call it only while holding the workspace lock: then no other run owns them. A stage killed between
    moving its old folder aside and moving the new one in leaves only ``.STAGE.old-PID``: that is the
    last complete state, so it is put back.
    """
    done = []
    for path in sorted(ws.iterdir()) if ws.is_dir() else []:
        match = _TEMPORARY.match(path.name)
        if match is None or not path.is_dir():
            continue
        final = ws / match["stage"]
        if match["kind"] == "old" and not final.exists():
            path.rename(final)
            done.append(f"restored {final} from {path.name}")
        else:
            shutil.rmtree(path, ignore_errors=True)
            done.append(f"removed {path}")
    return done


def _lock_holder(directory_fd: int) -> str:
    """The PID holding an flock on the directory, from /proc/locks (Linux), or a plain description."""
    st = os.fstat(directory_fd)
    device = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return "another process"
    for line in lines:
        fields = line.split()
        if "FLOCK" in fields and device in fields:
            return f"PID {fields[fields.index(device) - 1]}"
    return "another process"


@contextmanager
def workspace_lock(ws: Path) -> Iterator[None]:
    """Hold the workspace's lock (an exclusive flock on its folder) for the duration of a run.

    A second run into the same workspace refuses at once, naming the holder; nested calls in one
    process re-enter. The lock goes with the process, so a killed run never leaves it behind.

    Raises:
        WorkspaceError: Another process holds the workspace.
    """
    try:
        ws.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WorkspaceError(f"{ws}: cannot create the workspace ({exc.strerror or exc})") from exc
    key = os.path.realpath(ws)
    if key in _HELD:
        fd, depth = _HELD[key]
        _HELD[key] = (fd, depth + 1)
    else:
        try:
            fd = os.open(key, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            raise WorkspaceError(f"{ws}: cannot use as a workspace ({exc.strerror or exc})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _lock_holder(fd) if exc.errno in (errno.EWOULDBLOCK, errno.EACCES) else str(exc)
            os.close(fd)
            raise WorkspaceError(
                f"{ws}: in use by another cellscan run ({holder}); wait for it to finish"
            ) from exc
        _HELD[key] = (fd, 1)
    try:
        yield
    finally:
        fd, depth = _HELD[key]
        if depth == 1:
            del _HELD[key]
            os.close(fd)
        else:
            _HELD[key] = (fd, depth - 1)
