"""The HTML report in headless Chromium: it loads offline, without console errors, and the 3D view renders.

Runs where Chromium is installed; CI installs it (``.ci/run``), so there it always runs. The
screenshot is kept as a test artefact in ``build/test-artifacts/report.png``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from factory import ROOT, EndToEnd

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
ARTIFACTS = ROOT / "build" / "test-artifacts"
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--allow-file-access-from-files",
    "--virtual-time-budget=8000",
]
pytestmark = pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"), reason="Chromium not installed"
)


@pytest.fixture(scope="module")
def report(end_to_end: EndToEnd) -> Path:
    return end_to_end.ws / "report" / "report.html"


def chromium(*args: str) -> subprocess.CompletedProcess[str]:
    assert CHROMIUM is not None, "CI must install Chromium (Debian package chromium)"
    # No network: the report must not need any (it is one self-contained file).
    return subprocess.run(
        [CHROMIUM, *FLAGS, "--proxy-server=127.0.0.1:9", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.slow
def test_report_is_self_contained(report: Path) -> None:
    text = report.read_text()
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", text)  # nothing fetched from anywhere
    for heading in (
        "Deviation, in 3D",
        "Statistics",
        "Static views",
        "Histogram",
        "Worst regions",
        "Uncertainty against the actual error",
        "After best-fit alignment",
        "Inputs",
    ):
        assert heading in text
    assert "deviation (mm)" in text  # every colour map has a legend with its unit


@pytest.mark.slow
def test_report_renders_in_chromium_without_console_errors(report: Path) -> None:
    dom = chromium("--enable-logging=stderr", "--v=0", "--dump-dom", report.as_uri())
    assert 'data-rendered="yes"' in dom.stdout, dom.stderr[-2000:]
    console = [line for line in dom.stderr.splitlines() if "CONSOLE" in line]
    assert not [line for line in console if re.search(r"error|uncaught", line, re.IGNORECASE)], console
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "report.png"
    shot.unlink(missing_ok=True)
    chromium("--window-size=1400,2200", f"--screenshot={shot}", report.as_uri())
    assert shot.is_file() and shot.stat().st_size > 50_000


@pytest.mark.slow
def test_labels_and_sections_render_in_chromium(end_to_end: EndToEnd, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from cellscan.pipeline.cli import cli

    ws = tmp_path / "ws"
    shutil.copytree(end_to_end.ws, ws)
    points = tmp_path / "points.csv"
    points.write_text("name,x,y,z\ntower_top,0.0,0.15,0.3\nplate,0.1,-0.25,0.02\n")
    args = [
        *end_to_end.args[3:],
        "--points",
        str(points),
        "--section",
        "x=0.05",
        "--section",
        "0,0,0.1,0,0,1",
    ]
    result = CliRunner().invoke(cli, ["report", "-o", str(ws), *args[args.index("--reference") :]])
    assert result.exit_code == 0, result.output
    page = ws / "report" / "report.html"
    dom = chromium("--dump-dom", page.as_uri()).stdout
    assert 'data-rendered="yes"' in dom
    labels = re.findall(r'<div class="label"[^>]*>([^<]*)</div>', dom)
    assert any(label.startswith("tower_top ") for label in labels), labels
    assert any(label.startswith("plate ") for label in labels), labels
    assert "<h2>Section x=0.05</h2>" in dom and "<h2>Section 0,0,0.1,0,0,1</h2>" in dom
    assert "<h2>Check points</h2>" in dom and "°" in dom  # the transforms in mm and degrees
