"""``cellscan demo``: the built-in demo runs end to end and checks itself against the truth."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from cellscan.pipeline.cli import cli


@pytest.mark.slow
def test_demo_end_to_end(tmp_path: Path) -> None:
    ws = tmp_path / "demo"
    result = CliRunner().invoke(cli, ["demo", "-o", str(ws), "--frames", "12", "--resolution", "212x120"])
    assert result.exit_code == 0, result.output
    assert (ws / "ingest" / "manifest.json").is_file()
    error = float(re.search(r"within ([0-9.e+-]+) m", result.output).group(1))  # type: ignore[union-attr]
    assert error < 1e-9
    mean = float(re.search(r"mean ([0-9.]+) mm", result.output).group(1))  # type: ignore[union-attr]
    assert 0.0 < mean < 3.0  # single frames: the D415 noise at 212x120, nothing merged
