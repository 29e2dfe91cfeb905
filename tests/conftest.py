"""Shared fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from factory import EndToEnd
from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
DATA = ROOT / "tests" / "data"

# Property tests: "ci" (the default) runs few examples, the same ones each time; "fuzz" (`make fuzz`)
# runs many, new ones each run. Tests that set max_examples themselves keep their number.
settings.register_profile(
    "ci",
    max_examples=25,
    deadline=None,
    derandomize=True,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "fuzz", max_examples=2000, deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The real recordings from other projects (../shared/data/real); CI must have them."""
    if not REAL.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{REAL} is missing; CI must provide ../shared beside the clone")
        pytest.skip(f"{REAL} not present")
    return REAL


@pytest.fixture(scope="session")
def end_to_end(tmp_path_factory: pytest.TempPathFactory) -> EndToEnd:
    """Ingest, merge and report ``tests/data/sim_part_a.mcap`` once per session (slow tests only)."""
    from click.testing import CliRunner

    from cellscan.pipeline.cli import cli
    from cellscan.recordings.sim import scripted
    from cellscan.recordings.sim.scenes import scene_path

    ws = tmp_path_factory.mktemp("end-to-end") / "ws"
    pose = ",".join(str(v) for v in (*scripted.DEFAULT_BASE_T_PART[:3, 3], 0, 0, 0))
    args = [
        "run",
        str(DATA / "sim_part_a.mcap"),
        "-o",
        str(ws),
        "--reference",
        str(scene_path("part_a")),
        "--part-pose",
        pose,
        "--tolerance",
        "1.0",
        "--best-fit",
    ]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    return EndToEnd(ws, args, result.output)


@pytest.fixture
def end_to_end_copy(end_to_end: EndToEnd, tmp_path: Path) -> Path:
    """A copy of the shared end-to-end workspace, for tests that damage it."""
    import shutil

    return Path(shutil.copytree(end_to_end.ws, tmp_path / "ws"))
