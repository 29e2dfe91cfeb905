"""The DAG runner: manifests, skipping, --force, and no half-written artefacts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from factory import write_scan

from cellscan.pipeline import runner
from cellscan.pipeline.artefacts import sha256_file, sha256_tree
from cellscan.pipeline.errors import WorkspaceError
from cellscan.pipeline.runner import run_stage
from cellscan.recordings.formats.errors import RecordingContentError
from cellscan.recordings.formats.topics import TopicOverrides
from cellscan.stages.ingest import IngestSettings
from cellscan.stages.merge import MergeSettings


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    path: Path = write_scan(tmp_path / "scan.mcap", "mcap-ros2").path
    return path


def test_manifest_records_what_the_issue_asks(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"
    run = run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    assert not run.skipped
    manifest = json.loads((ws / "ingest" / "manifest.json").read_text())
    assert manifest["stage"] == "ingest" and manifest["cellscan_version"] == runner.cellscan_version()
    assert manifest["parameters"] == IngestSettings().to_params()
    assert manifest["inputs"]["recording"] == {"path": str(recording), "sha256": sha256_file(recording)}
    assert set(manifest["outputs"]) == {"frames.parquet", "camera.parquet", "joints.parquet", "poses.parquet"}
    for name, out in manifest["outputs"].items():
        assert out["sha256"] == sha256_file(ws / "ingest" / name)
    assert manifest["counts"]["frames"] == 5 and manifest["seconds"] >= 0
    assert manifest["started"] <= manifest["finished"]


def test_unchanged_inputs_skip_and_force_reruns(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"
    first = run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    second = run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    assert second.skipped and second.manifest == first.manifest
    forced = run_stage(ws, "ingest", IngestSettings(), {"recording": recording}, force=True)
    assert not forced.skipped
    assert forced.manifest["outputs"] == first.manifest["outputs"]  # deterministic artefacts


def test_changed_parameters_or_recording_rerun(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"
    run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    assert not run_stage(ws, "ingest", IngestSettings(time_offset_s=0.01), {"recording": recording}).skipped
    moved = recording.rename(tmp_path / "moved.mcap")
    assert run_stage(
        ws, "ingest", IngestSettings(time_offset_s=0.01), {"recording": moved}
    ).skipped  # content, not path
    other = write_scan(tmp_path / "other.mcap", "mcap-ros2", seed=1).path
    assert not run_stage(ws, "ingest", IngestSettings(time_offset_s=0.01), {"recording": other}).skipped


def test_damaged_output_reruns(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"
    run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    (ws / "ingest" / "poses.parquet").write_bytes(b"")
    assert not run_stage(ws, "ingest", IngestSettings(), {"recording": recording}).skipped


def test_failed_stage_leaves_previous_artefacts_and_no_temporary(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"
    good = run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(recording.read_bytes()[:200])
    with pytest.raises(Exception, match="truncated"):
        run_stage(ws, "ingest", IngestSettings(), {"recording": bad})
    assert sorted(p.name for p in ws.iterdir()) == ["ingest"]
    assert json.loads((ws / "ingest" / "manifest.json").read_text()) == good.manifest


def test_interrupted_stage_leaves_nothing(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"

    def interrupt(done: int, total: int) -> None:
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage(ws, "ingest", IngestSettings(), {"recording": recording}, progress=interrupt)
    assert list(ws.iterdir()) == []


def test_stage_error_leaves_nothing(tmp_path: Path, recording: Path) -> None:
    ws = tmp_path / "ws"
    with pytest.raises(
        RecordingContentError, match=r"topic /tf_static \(camera_info\) has type tf2_msgs/msg/TFMessage"
    ):
        run_stage(
            ws,
            "ingest",
            IngestSettings(topics=TopicOverrides(camera_info="/tf_static")),
            {"recording": recording},
        )
    assert list(ws.iterdir()) == []


def test_missing_upstream_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(
        WorkspaceError, match=r"ws/ingest: no manifest.json; run `cellscan ingest` into this workspace first"
    ):
        run_stage(tmp_path / "ws", "merge", MergeSettings(), {})


def test_tree_hash_covers_names_and_contents(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x").write_text("1")
    first = sha256_tree(tmp_path / "a")
    (tmp_path / "a" / "x").rename(tmp_path / "a" / "y")
    assert sha256_tree(tmp_path / "a") != first


def test_other_code_makes_a_stage_stale(
    tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ws = tmp_path / "ws"
    first = run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    assert first.manifest["code_sha256"] == runner.code_sha256()
    assert run_stage(ws, "ingest", IngestSettings(), {"recording": recording}).skipped
    monkeypatch.setattr(runner, "code_sha256", lambda: "0" * 64)
    assert not run_stage(ws, "ingest", IngestSettings(), {"recording": recording}).skipped
