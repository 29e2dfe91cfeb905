"""What every command must do with any input: finish with a sane result or one clear line, never more.

Not a test module. :func:`invoke` runs a command in-process through click's ``CliRunner``;
:class:`CliWorker` runs commands in a child process, so that a crash in native code shows as a signal
instead of killing pytest. Both return an :class:`Outcome` for :func:`check_outcome` and
:func:`check_workspace`.
"""

from __future__ import annotations

import json
import re
import select
import subprocess
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
from click.testing import CliRunner

from cellscan.pipeline.artefacts import MANIFEST, read_manifest, verify_outputs
from cellscan.pipeline.cli import cli

TEMPORARY = re.compile(r"^\..+\.(tmp|old)-\d+$")
WORKER = Path(__file__).with_name("cli_worker.py")
WORKER_TIMEOUT_S = 120.0  # far beyond any command on these inputs: only a hang reaches it


@dataclass(frozen=True)
class Outcome:
    """How one command ended.

    Attributes:
        args: The command line.
        exit_code: Its exit status.
        stdout: What it printed to stdout.
        stderr: What it printed to stderr.
        error: The traceback of an exception other than ``SystemExit`` that escaped, else None.
    """

    args: tuple[str, ...]
    exit_code: int
    stdout: str
    stderr: str
    error: str | None

    def describe(self) -> str:
        """Everything about the outcome, for assertion messages."""
        return (
            f"cellscan {' '.join(self.args)}\nexit {self.exit_code}\n--- stdout\n{self.stdout}"
            f"--- stderr\n{self.stderr}" + (f"--- exception\n{self.error}" if self.error else "")
        )


def run_cli(args: list[str]) -> dict[str, Any]:
    """Run ``cellscan ARGS`` with ``CliRunner`` and return the outcome as a JSON-ready dict."""
    result = CliRunner().invoke(cli, args)
    error = None
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        assert result.exc_info is not None
        error = "".join(traceback.format_exception(*result.exc_info))
    return {
        "args": args,
        "exit_code": result.exit_code,
        "stdout": result.stdout,
        "stderr": result.stderr,
        "error": error,
    }


def invoke(*args: str | Path) -> Outcome:
    """Run ``cellscan ARGS`` in this process."""
    out = run_cli([str(a) for a in args])
    return Outcome(tuple(out["args"]), out["exit_code"], out["stdout"], out["stderr"], out["error"])


class CliWorker:
    """A child process that runs commands with ``CliRunner``, one JSON line in and one out."""

    def __init__(self) -> None:
        self._process: subprocess.Popen[str] | None = None

    def _start(self) -> subprocess.Popen[str]:
        if self._process is None or self._process.poll() is not None:
            self._process = subprocess.Popen(
                [sys.executable, str(WORKER)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
        return self._process

    def invoke(self, *args: str | Path) -> Outcome:
        """Run ``cellscan ARGS`` in the worker.

        Raises:
            AssertionError: The worker died (a signal, in native code), or hung.
        """
        process = self._start()
        assert process.stdin is not None and process.stdout is not None
        line = [str(a) for a in args]
        process.stdin.write(json.dumps(line) + "\n")
        process.stdin.flush()
        ready, _, _ = select.select([process.stdout], [], [], WORKER_TIMEOUT_S)
        reply = process.stdout.readline() if ready else ""
        if not reply:
            if not ready:
                process.kill()
            code = process.wait()
            self._process = None
            what = f"killed by signal {-code}" if code < 0 else f"exited with {code}"
            raise AssertionError(
                f"cellscan {' '.join(line)}: the process {what}" if ready else f"hung: {line}"
            )
        out = json.loads(reply)
        return Outcome(tuple(out["args"]), out["exit_code"], out["stdout"], out["stderr"], out["error"])

    def close(self) -> None:
        """Stop the worker."""
        if self._process is not None and self._process.poll() is None:
            assert self._process.stdin is not None
            self._process.stdin.close()
            self._process.wait(timeout=30)
        self._process = None


def check_outcome(outcome: Outcome) -> None:
    """Exit 0, or exit 1 with one ``Error:`` line, or exit 2 with click's usage block; never a traceback."""
    text = outcome.describe()
    assert outcome.error is None, text
    assert "Traceback" not in outcome.stdout + outcome.stderr, text
    assert outcome.exit_code in (0, 1, 2), text
    lines = [line for line in outcome.stderr.splitlines() if not line.startswith("warning: ")]
    if outcome.exit_code == 1:
        assert len(lines) == 1, text
        assert lines[0].startswith("Error: ") and len(lines[0]) > len("Error: "), text
    elif outcome.exit_code == 2:
        assert lines[0].startswith("Usage: "), text
        assert lines[-1].startswith("Error: "), text
        assert sum(line.startswith("Error") for line in lines) == 1, text
    else:
        assert not lines, text


def usage_error(outcome: Outcome) -> str:
    """The usage error's message line (exit 2), for checking which option it names."""
    assert outcome.exit_code == 2, outcome.describe()
    return outcome.stderr.splitlines()[-1]


def check_workspace(ws: Path) -> None:
    """No temporary stage folder is left, and every stage folder holds its manifest and its outputs."""
    if not ws.exists():
        return
    for entry in sorted(ws.iterdir()):
        assert not TEMPORARY.match(entry.name), f"{entry}: a temporary stage folder was left behind"
        if entry.is_dir():
            manifest = read_manifest(entry)
            assert manifest is not None, f"{entry}: stage folder without {MANIFEST}"
            assert not verify_outputs(entry, manifest), f"{entry}: outputs differ from {MANIFEST}"


def check_ingest(ws: Path) -> dict[str, Any]:
    """A successful ingest wrote consistent artefacts: frames, camera, joints and poses agree.

    Returns:
        The manifest's counts.
    """
    import numpy as np

    manifest = read_manifest(ws / "ingest")
    assert manifest is not None, f"{ws}: ingest succeeded but wrote no manifest"
    counts: dict[str, Any] = manifest["counts"]
    frames = pq.read_table(ws / "ingest" / "frames.parquet").to_pydict()
    assert counts["frames"] >= 1, counts
    assert len(frames["index"]) == counts["frames"], counts
    stamps = np.asarray(frames["stamp_ns"], dtype=np.int64)
    assert np.all(np.diff(stamps) > 0), f"frame stamps not increasing: {stamps.tolist()}"
    assert all(v > 0 for v in frames["valid_pixels"]), frames["valid_pixels"]
    camera = pq.read_table(ws / "ingest" / "camera.parquet").to_pylist()[0]
    for key in ("fx", "fy", "cx", "cy", "depth_scale"):
        assert np.isfinite(camera[key]), f"camera.parquet {key} = {camera[key]}"
    assert camera["width"] > 0 and camera["height"] > 0 and camera["depth_scale"] > 0, camera
    assert all(np.isfinite(camera["distortion"])), camera
    poses = pq.read_table(ws / "ingest" / "poses.parquet").to_pydict()
    assert len(poses["index"]) == counts["poses"] <= counts["frames"], counts
    for column in ("base_T_flange", "base_T_camera"):
        for matrix in poses[column]:
            assert matrix is None or np.all(np.isfinite(matrix)), f"poses.parquet {column}: {matrix}"
    joints = pq.read_table(ws / "ingest" / "joints.parquet").to_pandas()
    assert len(joints) == counts["joint_samples"], counts
    assert np.all(np.isfinite(joints.drop(columns="stamp_ns").to_numpy())), "non-finite joint positions"
    return counts


def check_merge(ws: Path) -> dict[str, Any]:
    """A successful merge wrote a cloud of finite points, as many as its manifest counts.

    Returns:
        The manifest's counts.
    """
    import numpy as np
    import open3d as o3d

    manifest = read_manifest(ws / "merge")
    assert manifest is not None, f"{ws}: merge succeeded but wrote no manifest"
    counts: dict[str, Any] = manifest["counts"]
    cloud = o3d.io.read_point_cloud(ws / "merge" / "cloud.ply")
    points = np.asarray(cloud.points)
    assert len(points) == counts["points"] > 0, counts
    assert np.all(np.isfinite(points)), "non-finite points in cloud.ply"
    return counts
