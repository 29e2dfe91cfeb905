"""Ingest of recovered recordings: the manifest says so, the artefacts match an intact cut recording."""

from __future__ import annotations

import heapq
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow.parquet as pq
import pytest
from factory import DEPTH_TOPIC, write_scan
from mcap.reader import make_reader
from rosbags.rosbag1 import Reader as Bag1Reader

from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.writer import RecordingWriter
from cellscan.stages.ingest import IngestSettings, ingest

if TYPE_CHECKING:
    from factory import ScanTruth

    from cellscan.recordings.formats.writer import Format


def long_scan(path: Path, fmt: Format) -> ScanTruth:
    """16 frames at 4 fps span 3.75 s: the writer's 1 s batches make several chunks."""
    return write_scan(path, fmt, n_frames=16, fps=4.0, width=40, height=30)


ARTEFACTS = ("frames", "camera", "joints", "poses")


def third_chunk(path: Path) -> int:
    """Byte offset of a bag's or MCAP file's third chunk (the writer's batches make several)."""
    if path.suffix == ".bag":
        with Bag1Reader(path) as bag:
            return sorted(bag.chunks)[2]
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(c.chunk_start_offset for c in summary.chunk_indexes)[2]


def cut_at_message_counts(source: Path, dest: Path, fmt: Format, counts: dict[str, int]) -> None:
    """Write the first ``counts[topic]`` messages of each topic of an intact recording, in log-time order."""
    with open_recording(source) as rec:
        streams = [
            [(m.log_time_ns, topic, rec.topics[topic].msgtype, m.msg) for m in rec.messages([topic])][:n]
            for topic, n in sorted(counts.items())
        ]
    with RecordingWriter(dest, fmt) as writer:
        for log_time, topic, msgtype, msg in heapq.merge(*streams, key=lambda item: item[0]):
            writer.write(topic, msgtype, msg, log_time)


def ingest_into(recording: Path, out: Path) -> dict[str, object]:
    out.mkdir()
    summary = ingest(recording, IngestSettings(), out)
    return {"counts": summary.counts, "warnings": summary.warnings, "notes": summary.notes}


@pytest.mark.parametrize(
    ("fmt", "name"),
    [("ros1", "scan.bag"), ("mcap-ros2", "scan.mcap"), ("mcap-ros1", "scan.mcap"), ("ros2-mcap", "bag")],
)
def test_recovered_ingest_equals_an_intact_recording_cut_at_the_same_message(
    tmp_path: Path, fmt: Format, name: str
) -> None:
    truth = long_scan(tmp_path / name, fmt)
    cut = tmp_path / "cut" / name
    if truth.path.is_dir():
        shutil.copytree(truth.path, cut)
        (cut / "metadata.yaml").unlink()
        storage = next(cut.glob("*.mcap"))
    else:
        cut.parent.mkdir()
        shutil.copyfile(truth.path, cut)
        storage = cut
    with storage.open("r+b") as f:
        f.truncate(third_chunk(storage) + 500)

    recovered = ingest_into(cut, tmp_path / "recovered")
    counts = recovered["counts"]
    assert isinstance(counts, dict)
    recovery = counts["recovered"]
    assert 0 < recovery["recovered"][DEPTH_TOPIC] == counts["frames"] < len(truth.frames)
    assert recovery["messages"] == sum(recovery["recovered"].values())
    assert recovery["lost"][0].startswith("the last 500 bytes (from byte")
    warning = next(w for w in recovered["warnings"] if "recovered" in w)  # type: ignore[attr-defined]
    assert warning.startswith(f"{cut}: recovered {recovery['messages']} messages (")
    assert warning.endswith(f"; ingested {counts['frames']} frames from it")
    assert recovered["notes"] == []

    intact = tmp_path / "intact" / name
    intact.parent.mkdir()
    cut_at_message_counts(truth.path, intact, fmt, recovery["recovered"])
    expected = ingest_into(intact, tmp_path / "expected")
    assert "recovered" not in expected["counts"]  # type: ignore[operator]
    for artefact in ARTEFACTS:
        got = pq.read_table(tmp_path / "recovered" / f"{artefact}.parquet")
        want = pq.read_table(tmp_path / "expected" / f"{artefact}.parquet")
        assert got.equals(want, check_metadata=True), artefact


def test_ingest_of_a_recording_with_nothing_readable_is_an_error(tmp_path: Path) -> None:
    truth = long_scan(tmp_path / "scan.bag", "ros1")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(truth.path.read_bytes()[:5000])
    (tmp_path / "out").mkdir()
    with pytest.raises(
        Exception,
        match=r"cut.bag: the bag cannot be read through its index \(.*\), and it is truncated before its first readable",
    ):
        ingest(cut, IngestSettings(), tmp_path / "out")
