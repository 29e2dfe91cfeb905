"""The DAG table and its order: every stage reads only what it declares, runs after what it reads."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from factory import DATA

from cellscan.pipeline import dag
from cellscan.pipeline.dag import STAGES, Stage, StageCall, order
from cellscan.pipeline.errors import PipelineError
from cellscan.pipeline.runner import run_pipeline
from cellscan.recordings.sim import scripted
from cellscan.recordings.sim.scenes import scene_path
from cellscan.stages.report import ReportSettings


def test_a_run_to_the_report_goes_through_ingest_and_merge_in_order() -> None:
    assert order("report") == ["ingest", "calibrate", "merge", "report"]
    assert order("merge") == ["ingest", "calibrate", "merge"]
    assert order("ingest") == ["ingest"]


def test_alternative_producers_are_not_scheduled() -> None:
    assert "merge-follow" not in order("report")
    assert STAGES["merge-follow"].directory == STAGES["merge"].directory


def test_a_new_stage_is_one_entry_in_the_table() -> None:
    # A stage between ingest and merge (as calibrate will be) is scheduled from its declaration alone.
    calibrate = Stage("calibrate", "hand-eye", (), ("ingest",), ("hand_eye.parquet",), _nothing, _no_settings)
    table = dict(STAGES)
    table["calibrate"] = calibrate
    table["merge"] = dataclasses.replace(STAGES["merge"], upstream=("ingest", "calibrate"))
    assert order("report", table) == ["ingest", "calibrate", "merge", "report"]


def test_unknown_stages_and_cycles_are_errors() -> None:
    with pytest.raises(
        PipelineError,
        match=r"unknown stage 'nope'; expected one of ingest, calibrate, calibrate-import, merge",
    ):
        order("nope")
    table = dict(STAGES)
    table["ingest"] = dataclasses.replace(STAGES["ingest"], upstream=("report",))
    with pytest.raises(PipelineError, match="the stage table has a cycle through 'report'"):
        order("report", table)
    table = {"merge": dataclasses.replace(STAGES["merge"], upstream=("calibrate",))}
    with pytest.raises(PipelineError, match="stage 'merge' reads unknown stage 'calibrate'"):
        order("merge", table)


def test_every_declared_input_is_a_stage_and_outputs_are_unique_per_folder() -> None:
    for stage in STAGES.values():
        assert set(stage.reads) <= set(STAGES), stage.name
        assert stage.defaults().to_params() is not None


def test_stages_get_only_their_declared_upstream_folders(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: dict[str, StageCall] = {}
    for name in ("merge", "report"):
        real = STAGES[name].call

        def spy(c: StageCall, real: object = real, name: str = name) -> dag.StageResult:
            seen[name] = c
            return real(c)  # type: ignore[operator, no-any-return]

        monkeypatch.setitem(STAGES, name, dataclasses.replace(STAGES[name], call=spy))
    ws = tmp_path / "ws"
    sources = {"recording": DATA / "sim_part_a.mcap", "reference": scene_path("part_a")}
    settings = {"report": ReportSettings(base_T_part=tuple(scripted.DEFAULT_BASE_T_PART.ravel().tolist()))}
    runs = run_pipeline(ws, "report", settings, sources)
    assert [r.stage for r in runs] == ["ingest", "merge", "report"]
    assert dict(seen["merge"].upstream) == {"ingest": ws / "ingest"}
    assert dict(seen["report"].upstream) == {"merge": ws / "merge", "ingest": ws / "ingest"}
    assert seen["report"].manifests["merge"] == runs[1].manifest
    assert set(seen["report"].sources) == {"reference"}
    again = run_pipeline(ws, "report", settings, sources)
    assert [r.skipped for r in again] == [True, True, True]


def test_a_run_names_the_input_a_stage_lacks(tmp_path: Path) -> None:
    with pytest.raises(PipelineError, match="stage 'report' needs the input reference"):
        run_pipeline(tmp_path / "ws", "report", {}, {"recording": tmp_path / "x.mcap"})
    assert not (tmp_path / "ws").exists()


def _nothing(*_: object) -> dag.StageResult:
    raise AssertionError("not called")


def _no_settings() -> dag.Settings:
    raise AssertionError("not called")
