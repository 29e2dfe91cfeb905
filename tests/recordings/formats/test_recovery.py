"""Recordings a killed writer left or that were cut short: what the reader recovers from each."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from factory import DEPTH_TOPIC, ROOT, write_scan
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import MessageIndex
from rosbags.rosbag1 import Reader as Bag1Reader

from cellscan.recordings.formats.depth import decode_depth
from cellscan.recordings.formats.errors import RecordingFormatError
from cellscan.recordings.formats.reader import Recording, open_recording

if TYPE_CHECKING:
    from factory import ScanTruth

    from cellscan.recordings.formats.writer import Compression, Format


def long_scan(path: Path, fmt: Format) -> ScanTruth:
    """16 frames at 4 fps span 3.75 s: the writer's 1 s batches make several chunks."""
    return write_scan(path, fmt, n_frames=16, fps=4.0, width=40, height=30)


SINGLE_FILE = [
    ("ros1", "scan.bag"),
    ("mcap-ros1", "scan.mcap"),
    ("mcap-ros2", "scan.mcap"),
    ("ros2-mcap", "bag"),
]


def storage_file(truth: ScanTruth) -> Path:
    return truth.path if truth.path.is_file() else next(truth.path.glob("*.mcap"))


def chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start, end, depth messages) of every chunk record of an intact bag or MCAP file."""
    if path.suffix == ".bag":
        with Bag1Reader(path) as bag:
            conn = next(c for c in bag.connections if c.topic == DEPTH_TOPIC)
            per_chunk = [e.chunk_pos for e in bag.indexes[conn.id]]
            return [
                (pos, chunk.datapos + chunk.datasize, per_chunk.count(pos))
                for pos, chunk in sorted(bag.chunks.items())
            ]
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        depth = next(cid for cid, ch in summary.channels.items() if ch.topic == DEPTH_TOPIC)
        result = []
        for index in summary.chunk_indexes:
            count = 0
            if depth in index.message_index_offsets:
                f.seek(index.message_index_offsets[depth])
                stream = ReadDataStream(f)
                stream.read1(), stream.read8()
                count = len(MessageIndex.read(stream).records)
            start = index.chunk_start_offset
            result.append((start, start + index.chunk_length, count))
        return result


def summary_start(path: Path) -> int:
    """Where an MCAP file's data section ends (its DataEnd record), or a bag's index starts."""
    if path.suffix == ".bag":
        with path.open("rb") as f:
            header = f.read(4096)
        return int.from_bytes(header[header.index(b"index_pos=") + 10 :][:8], "little")
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        return max(
            c.chunk_start_offset + c.chunk_length + c.message_index_length for c in summary.chunk_indexes
        )


def cut_copy(source: Path, dest: Path, at: int) -> Path:
    """Copy a recording (file or bag folder) with its storage file cut to ``at`` bytes."""
    if source.is_dir():
        shutil.copytree(source, dest)
        target = next(dest.glob("*.mcap"))
    else:
        shutil.copyfile(source, dest)
        target = dest
    with target.open("r+b") as f:
        f.truncate(at)
    return dest


def depth_frames(rec: Recording) -> list[np.ndarray]:
    info = rec.topics[DEPTH_TOPIC]
    return [decode_depth(m.msg, info.msgtype, "test")[0] for m in rec.messages([DEPTH_TOPIC])]


def assert_prefix(rec: Recording, truth: ScanTruth, expected: int) -> None:
    frames = depth_frames(rec)
    assert len(frames) == expected
    for got, original in zip(frames, truth.frames, strict=False):
        np.testing.assert_array_equal(got, original)
    assert rec.recovery is not None
    assert rec.recovery.recovered[DEPTH_TOPIC] == expected


@pytest.mark.parametrize(("fmt", "name"), SINGLE_FILE)
@pytest.mark.parametrize("where", ["mid-chunk", "after a chunk", "before the summary", "inside the summary"])
def test_cut_recordings_give_back_every_whole_chunk(
    tmp_path: Path, fmt: Format, name: str, where: str
) -> None:
    truth = long_scan(tmp_path / name, fmt)
    storage = storage_file(truth)
    layout = chunks(storage)
    assert len(layout) >= 4, layout
    end_of_data = summary_start(storage)
    at, expected = {
        "mid-chunk": ((layout[2][0] + layout[2][1]) // 2, sum(c[2] for c in layout[:2])),
        "after a chunk": (layout[3][0], sum(c[2] for c in layout[:3])),
        "before the summary": (end_of_data, len(truth.frames)),
        "inside the summary": (end_of_data + 40, len(truth.frames)),
    }[where]
    assert 0 < expected <= len(truth.frames)
    cut = cut_copy(truth.path, tmp_path / f"cut_{name}", at)
    with open_recording(cut) as rec:
        assert_prefix(rec, truth, expected)
        assert rec.recovery is not None
        assert rec.recovery.describe().startswith(f"recovered {rec.recovery.messages} messages (")
        if where == "mid-chunk":
            assert (
                f"the last {at - layout[2][0]} bytes (from byte {layout[2][0]} on) hold no complete record"
                in (rec.recovery.describe())
            )
        assert rec.notes[-1] == rec.recovery.describe()


@pytest.mark.parametrize(
    ("fmt", "compression", "name"),
    [
        ("ros1", "lz4", "scan.bag"),
        ("ros1", "bz2", "scan.bag"),
        ("mcap-ros1", "lz4", "scan.mcap"),
        ("mcap-ros2", "zstd", "scan.mcap"),
    ],
)
def test_compressed_chunks_are_recovered(
    tmp_path: Path, fmt: Format, compression: Compression, name: str
) -> None:
    truth = write_scan(
        tmp_path / name, fmt, n_frames=16, fps=4.0, width=40, height=30, compression=compression
    )
    layout = chunks(truth.path)
    cut = cut_copy(truth.path, tmp_path / f"cut_{name}", (layout[3][0] + layout[3][1]) // 2)
    with open_recording(cut) as rec:
        assert_prefix(rec, truth, sum(c[2] for c in layout[:3]))


@pytest.mark.parametrize(
    ("fmt", "name", "reason"),
    [
        ("ros1", "scan.bag", "the bag cannot be read through its index"),
        (
            "mcap-ros2",
            "scan.mcap",
            "the MCAP file has no footer (its writer did not finish it, or it was cut short)",
        ),
        ("ros2-mcap", "bag", "rosbags cannot open the bag"),
    ],
)
def test_cut_reasons(tmp_path: Path, fmt: Format, name: str, reason: str) -> None:
    truth = long_scan(tmp_path / name, fmt)
    layout = chunks(storage_file(truth))
    cut = cut_copy(truth.path, tmp_path / f"cut_{name}", layout[1][0])
    with open_recording(cut) as rec:
        assert rec.recovery is not None
        assert rec.recovery.reason.startswith(reason)


@pytest.mark.parametrize(("fmt", "name"), SINGLE_FILE)
def test_cut_before_the_first_chunk_is_an_error(tmp_path: Path, fmt: Format, name: str) -> None:
    truth = long_scan(tmp_path / name, fmt)
    first = chunks(storage_file(truth))[0]
    cut = cut_copy(truth.path, tmp_path / f"cut_{name}", first[0] + 100)
    with pytest.raises(
        RecordingFormatError, match=r"is truncated before its first readable message \(the last 100 bytes"
    ):
        open_recording(cut)


def test_a_chunk_that_fails_its_crc_is_skipped_and_named(tmp_path: Path) -> None:
    truth = long_scan(tmp_path / "scan.mcap", "mcap-ros2")
    layout = chunks(truth.path)
    data = bytearray(truth.path.read_bytes()[: summary_start(truth.path)])  # no summary: must scan
    data[layout[1][1] - 10] ^= 0xFF  # inside chunk 1's last message
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with open_recording(bad) as rec:
        frames = depth_frames(rec)
        assert rec.recovery is not None
        assert f"the chunk at byte {layout[1][0]} (log time" in rec.recovery.describe()
        assert "is unreadable (crc validation failed in Chunk" in rec.recovery.describe()
    kept = [i for i in range(len(truth.frames)) if not layout[0][2] <= i < layout[0][2] + layout[1][2]]
    assert len(frames) == len(kept) == len(truth.frames) - layout[1][2]
    for got, i in zip(frames, kept, strict=True):
        np.testing.assert_array_equal(got, truth.frames[i])


def test_intact_recordings_are_read_normally(tmp_path: Path) -> None:
    truth = long_scan(tmp_path / "scan.mcap", "mcap-ros2")
    with open_recording(truth.path) as rec:
        assert rec.recovery is None
        assert rec.notes == []


@pytest.mark.parametrize("fmt", ["ros2-mcap", "ros2-sqlite3"])
@pytest.mark.parametrize("metadata", ["missing", "cut"])
def test_ros2_bag_without_usable_metadata(tmp_path: Path, fmt: Format, metadata: str) -> None:
    truth = long_scan(tmp_path / "bag", fmt)
    meta = truth.path / "metadata.yaml"
    if metadata == "missing":
        meta.unlink()
    else:
        meta.write_text(meta.read_text()[:300])
    with open_recording(truth.path) as rec:
        assert rec.format == f"ROS 2 bag ({fmt.removeprefix('ros2-')})"
        assert rec.path == truth.path
        assert_prefix(rec, truth, len(truth.frames))
        assert rec.recovery is not None
        if metadata == "missing":
            assert rec.recovery.reason == "the bag has no metadata.yaml (its writer did not finish it)"
        else:
            assert rec.recovery.reason.startswith("rosbags cannot open the bag (")


def test_bag_folder_with_nothing_to_recover(tmp_path: Path) -> None:
    (tmp_path / "bag").mkdir()
    with pytest.raises(
        RecordingFormatError,
        match=r"bag: folder has no metadata.yaml; expected a ROS 2 bag folder \(or one .mcap or .db3 storage file",
    ):
        open_recording(tmp_path / "bag")


# --- killed writers ---------------------------------------------------------------------------------

# Writes 100x80 uint16 frames (16 kB) 0.1 s apart with a joint state each, printing each frame's index
# once write_depth has returned; frame i is filled with i, so any recovered frame names itself.
CHILD = """
import sys
import numpy as np
from pathlib import Path
from cellscan.recordings.formats.writer import RecordingWriter
writer = RecordingWriter(Path(sys.argv[1]), sys.argv[2])
for i in range(100_000):
    stamp = 1_700_000_000 * 10**9 + i * 100_000_000
    writer.write_joint_state("/joint_states", stamp, ["joint_1"], [i * 0.001])
    writer.write_depth("/camera/camera/depth/image_rect_raw", stamp, np.full((80, 100), i, np.uint16), frame_id="c")
    print(i, flush=True)
"""
KILL_AFTER_BYTES = 1_500_000
# A batch spans at most 1 s of log time (10 frames here) before it goes to disk.
MAX_FRAMES_LOST = 11
KILL_FORMATS = [
    ("ros1", "k.bag"),
    ("ros2-mcap", "k"),
    ("ros2-sqlite3", "k"),
    ("mcap-ros2", "k.mcap"),
    ("mcap-ros1", "k.mcap"),
]


def recording_size(path: Path) -> int:
    """Bytes written so far; sqlite3's journal files come and go while the writer runs."""
    files = list(path.iterdir()) if path.is_dir() else [path]
    size = 0
    for file in files:
        with contextlib.suppress(FileNotFoundError):
            size += file.stat().st_size
    return size


def write_and_kill(path: Path, fmt: str) -> int:
    """Run a writer in a child process, SIGKILL it once the recording passes a size; frames it wrote."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT / ".mypy_shim"), os.environ.get("PYTHONPATH", "")]),
    }
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), fmt], stdout=subprocess.PIPE, text=True, env=env
    )
    assert child.stdout is not None
    try:
        deadline = time.monotonic() + 20
        while recording_size(path) < KILL_AFTER_BYTES:
            assert child.poll() is None, "the writer exited before it was killed"
            assert time.monotonic() < deadline, "the writer wrote too little"
            time.sleep(0.01)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return len(child.stdout.read().split())


@pytest.mark.parametrize(("fmt", "name"), KILL_FORMATS)
def test_a_killed_capture_leaves_a_readable_recording(tmp_path: Path, fmt: str, name: str) -> None:
    written = write_and_kill(tmp_path / name, fmt)
    with open_recording(tmp_path / name) as rec:
        frames = depth_frames(rec)
        assert rec.recovery is not None
        joints = rec.recovery.recovered["/joint_states"]
        assert f"recovered {rec.recovery.messages} messages (" in rec.notes[-1]
    assert 0 < written - MAX_FRAMES_LOST <= len(frames) <= written
    assert joints in (len(frames), len(frames) + 1)  # a joint state goes before its frame
    for i, frame in enumerate(frames):
        assert frame.shape == (80, 100)
        assert (frame == i).all()
    if fmt == "ros2-sqlite3":
        assert (tmp_path / name / f"{name}.db3-wal").exists()
        assert "messages written after the writer's last commit (its -wal file is left)" in rec.recovery.lost
