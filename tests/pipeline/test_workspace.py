"""Workspace rules with real processes: a killed stage, a corrupted artefact, two runs at once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from factory import DATA

from cellscan.pipeline.artefacts import clean_orphans, sha256_file, workspace_lock
from cellscan.pipeline.errors import WorkspaceError
from cellscan.pipeline.runner import run_pipeline, run_stage
from cellscan.recordings.sim import scripted
from cellscan.recordings.sim.scenes import scene_path
from cellscan.stages.ingest import IngestSettings
from cellscan.stages.report import ReportSettings

RECORDING = DATA / "sim_part_a.mcap"
POSE = tuple(scripted.DEFAULT_BASE_T_PART.ravel().tolist())
SOURCES = {"recording": RECORDING, "reference": scene_path("part_a")}
SETTINGS = {"report": ReportSettings(base_T_part=POSE)}

# The child runs the pipeline to the report and, inside STAGE, writes MARK and waits to be killed.
CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import numpy as np
    from cellscan.pipeline import dag
    from cellscan.pipeline.runner import run_pipeline
    from cellscan.recordings.sim.scenes import scene_path
    from cellscan.stages.report import ReportSettings
    import dataclasses

    ws, stage, mark, recording = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4])
    real = dag.STAGES[stage].call

    def hang(call):
        result = real(call)  # the outputs are written into the temporary folder, not yet renamed
        mark.write_text("inside")
        time.sleep(60)
        return result

    dag.STAGES[stage] = dataclasses.replace(dag.STAGES[stage], call=hang)
    pose = tuple(np.array({pose}).tolist())
    run_pipeline(ws, "report", {{"report": ReportSettings(base_T_part=pose)}},
                 {{"recording": recording, "reference": scene_path("part_a")}})
    """
)


def _outputs(ws: Path) -> dict[str, object]:
    """Every artefact's hash; the report's summary without its stage timings (they are the run's)."""
    out: dict[str, object] = {}
    for p in sorted(ws.rglob("*")):
        if p.name == "summary.json":
            out[str(p.relative_to(ws))] = {
                k: v for k, v in json.loads(p.read_text()).items() if k != "timings_s"
            }
        elif p.is_file() and p.name not in {"manifest.json", "report.html"}:
            out[str(p.relative_to(ws))] = sha256_file(p)
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The artefacts of an uninterrupted run."""
    ws = tmp_path_factory.mktemp("uninterrupted") / "ws"
    run_pipeline(ws, "report", SETTINGS, SOURCES)
    return _outputs(ws)


def _kill_inside(ws: Path, stage: str, tmp_path: Path) -> None:
    mark = tmp_path / f"{stage}.mark"
    code = CHILD.format(pose=list(POSE))
    child = subprocess.Popen([sys.executable, "-c", code, str(ws), stage, str(mark), str(RECORDING)])
    try:
        deadline = time.monotonic() + 120
        while not mark.exists():
            assert child.poll() is None, f"the child ended early with {child.returncode}"
            assert time.monotonic() < deadline, "the child never reached the stage"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait()


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["ingest", "merge", "report"])
def test_a_stage_killed_midway_reruns_to_the_same_artefacts(
    tmp_path: Path, stage: str, reference: dict[str, object]
) -> None:
    ws = tmp_path / "ws"
    _kill_inside(ws, stage, tmp_path)
    assert (ws / f".{stage}.tmp-{_only_pid(ws, stage)}").is_dir()
    assert not (ws / stage).exists()
    runs = run_pipeline(ws, "report", SETTINGS, SOURCES)
    order = ["ingest", "merge", "report"]
    assert [r.stage for r in runs if r.skipped] == order[: order.index(stage)]
    assert sorted(p.name for p in ws.iterdir()) == ["ingest", "merge", "report"]
    assert _outputs(ws) == reference


def _only_pid(ws: Path, stage: str) -> str:
    (left,) = [p.name for p in ws.iterdir() if p.name.startswith(f".{stage}.tmp-")]
    return left.rsplit("-", 1)[1]


def test_a_stage_killed_between_the_renames_gets_its_last_complete_folder(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    first = run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING})
    (ws / "ingest").rename(ws / ".ingest.old-4242")
    (ws / ".ingest.tmp-4242").mkdir()  # the new folder, half written
    again = run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING})
    assert again.skipped and again.manifest == first.manifest
    assert sorted(p.name for p in ws.iterdir()) == ["ingest"]


def test_clean_orphans_leaves_other_files_alone(tmp_path: Path) -> None:
    (tmp_path / ".merge.tmp-17").mkdir()
    (tmp_path / "notes.tmp-17").mkdir()
    (tmp_path / ".report.tmp-x").mkdir()
    assert clean_orphans(tmp_path) == [f"removed {tmp_path / '.merge.tmp-17'}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".report.tmp-x", "notes.tmp-17"]


def test_an_artefact_corrupted_in_place_is_not_fresh(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING})
    poses = ws / "ingest" / "poses.parquet"
    data = bytearray(poses.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other content
    poses.write_bytes(bytes(data))
    rerun = run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING})
    assert not rerun.skipped and sha256_file(poses) == rerun.manifest["outputs"]["poses.parquet"]["sha256"]


def test_a_stage_refuses_an_upstream_artefact_changed_after_it_was_written(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING})
    camera = ws / "ingest" / "camera.parquet"
    data = bytearray(camera.read_bytes())
    data[len(data) // 2] ^= 0xFF
    camera.write_bytes(bytes(data))
    from cellscan.stages.merge import MergeSettings

    with pytest.raises(
        WorkspaceError,
        match=r"ingest/camera.parquet: differs from what `cellscan ingest` wrote \(sha256 in .*ingest/manifest.json\); "
        r"rerun that stage with --force$",
    ):
        run_stage(ws, "merge", MergeSettings(), {})
    assert not (ws / "merge").exists()
    # A whole run reruns the changed stage first, so its downstream stages see consistent inputs.
    runs = run_pipeline(ws, "merge", {}, SOURCES)
    assert [r.skipped for r in runs] == [False, False]


def test_a_second_run_into_a_held_workspace_refuses_naming_the_holder(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    ws.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path\n"
            "from cellscan.pipeline.artefacts import workspace_lock\n"
            "with workspace_lock(Path(sys.argv[1])):\n"
            "    print('held', flush=True); time.sleep(60)\n",
            str(ws),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        with pytest.raises(WorkspaceError, match=rf"ws: in use by another cellscan run \(PID {holder.pid}\)"):
            run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING})
        assert list(ws.iterdir()) == []
    finally:
        holder.kill()
        holder.wait()
    # The lock goes with the process that held it.
    assert not run_stage(ws, "ingest", IngestSettings(), {"recording": RECORDING}).skipped


def test_nested_runs_in_one_process_reenter_the_lock(tmp_path: Path) -> None:
    with workspace_lock(tmp_path), workspace_lock(tmp_path):
        pass
    with workspace_lock(tmp_path):
        pass
