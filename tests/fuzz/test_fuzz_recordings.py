"""Fuzz the readers through the CLI: damaged and badly filled recordings of every format.

Each example runs ``inspect``, ``ingest`` and, when ingest succeeds, ``merge``, and checks that every
command ends with a sane result or one clear line and leaves no half-written artefact. The byte-level
mutations run in a child process, so that a crash in native code (a signal) fails the test instead of
killing pytest.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from factory import FIRST_STAMP_NS
from fuzz.checks import CliWorker, Outcome, check_ingest, check_merge, check_outcome, check_workspace, invoke
from fuzz.strategies import (
    FORMATS,
    MERGE_ARGS,
    ByteMutation,
    FrameSpec,
    ScanSpec,
    byte_mutations,
    recording_path,
    scan_specs,
    write_base,
    write_spec,
)
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from cellscan.recordings.formats.writer import Format

# tmp_path is shared by the examples of a test; each example makes its own folder inside it.
FIXTURES_OK = settings(suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def bases(tmp_path_factory: pytest.TempPathFactory) -> dict[Format, Path]:
    """One valid small scan per format, written once."""
    root = tmp_path_factory.mktemp("bases")
    return {fmt: write_base(root / fmt, fmt) for fmt in FORMATS}


@pytest.fixture(scope="module")
def worker() -> Iterator[CliWorker]:
    """A child process that runs the commands."""
    child = CliWorker()
    yield child
    child.close()


def known_truncation_refused(mutation: ByteMutation, outcome: Outcome) -> bool:
    """Known limitation: a truncated (unindexed) recording is refused with one line, not recovered."""
    return mutation.truncates and outcome.exit_code == 1


def check_inspect(outcome: Outcome) -> None:
    """``inspect --verify --json`` either fails cleanly or prints JSON whose counts were all read."""
    check_outcome(outcome)
    if outcome.exit_code == 0:
        info = json.loads(outcome.stdout)
        for topic in info["topics"]:
            assert topic["count"] is None or topic["read"] == topic["count"], topic


def ingest_then_merge(run: object, rec: Path, ws: Path, *merge_args: str) -> tuple[Outcome, Outcome | None]:
    """Ingest ``rec`` into ``ws`` and merge it when ingest succeeded, checking each step."""
    assert callable(run)
    ingested: Outcome = run("ingest", rec, "-o", ws)
    check_outcome(ingested)
    check_workspace(ws)
    if ingested.exit_code != 0:
        assert not (ws / "ingest").exists(), ingested.describe()
        return ingested, None
    check_ingest(ws)
    merged: Outcome = run("merge", "-o", ws, *MERGE_ARGS, *merge_args)
    return ingested, merged


@FIXTURES_OK
@given(fmt=st.sampled_from(FORMATS), mutation=byte_mutations)
def test_a_damaged_recording_gives_a_result_or_one_line(
    bases: dict[Format, Path], worker: CliWorker, tmp_path: Path, fmt: Format, mutation: ByteMutation
) -> None:
    case = Path(tempfile.mkdtemp(dir=tmp_path))
    rec = mutation.apply(bases[fmt], recording_path(case, fmt))
    inspected = worker.invoke("inspect", rec, "--verify", "--json")
    check_inspect(inspected)
    ingested, merged = ingest_then_merge(worker.invoke, rec, case / "ws")
    if known_truncation_refused(mutation, ingested):
        event("known: truncated recording refused with one line")
    if merged is not None:
        check_outcome(merged)
        check_workspace(case / "ws")
        if merged.exit_code == 0:
            check_merge(case / "ws")


def test_an_undamaged_recording_goes_through(
    bases: dict[Format, Path], worker: CliWorker, tmp_path: Path
) -> None:
    """The baseline of the byte mutations: every format's scan ingests and merges."""
    for fmt, rec in bases.items():
        ingested, merged = ingest_then_merge(worker.invoke, rec, tmp_path / fmt)
        assert ingested.exit_code == 0, ingested.describe()
        assert merged is not None and merged.exit_code == 0, merged and merged.describe()
        assert check_ingest(tmp_path / fmt)["frames"] == 3
        check_merge(tmp_path / fmt)


# Found by the campaign: a zero quaternion in /tf_static raised a traceback from ingest.
ZERO_QUATERNION = ScanSpec(
    "16UC1", False, (FrameSpec(FIRST_STAMP_NS, FIRST_STAMP_NS),), tf_quaternion=(0.0, 0.0, 0.0, 0.0)
)


@FIXTURES_OK
@given(fmt=st.sampled_from(FORMATS), spec=scan_specs(), method=st.sampled_from(["cylinder", "append_range"]))
@example(fmt="ros1", spec=ZERO_QUATERNION, method="append_range")
def test_bad_values_in_a_recording_give_a_result_or_one_line(
    tmp_path: Path, fmt: Format, spec: ScanSpec, method: str
) -> None:
    case = Path(tempfile.mkdtemp(dir=tmp_path))
    rec = write_spec(recording_path(case, fmt), fmt, spec)
    check_inspect(invoke("inspect", rec, "--verify", "--json"))
    ws = case / "ws"
    ingested, merged = ingest_then_merge(invoke, rec, ws, "--method", method)
    if ingested.exit_code == 0:
        # What ingest cannot do without must have been refused, not papered over.
        assert not spec.nonfinite_intrinsics, ingested.describe()
        assert not {"depth", "camera_info"} & spec.missing, ingested.describe()
        if spec.broken_hand_eye:
            assert check_ingest(ws)["hand_eye_source"] == "none", ingested.describe()
    if merged is None:
        return
    check_outcome(merged)
    check_workspace(ws)
    if merged.exit_code == 0:
        check_merge(ws)
