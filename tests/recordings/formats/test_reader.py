"""The reader refuses damaged recordings with one line naming the file."""

from __future__ import annotations

from pathlib import Path

import pytest
from factory import write_scan

from cellscan.recordings.formats.errors import RecordingFormatError
from cellscan.recordings.formats.reader import open_recording


def test_an_mcap_schema_that_is_not_utf8_is_a_format_error(tmp_path: Path) -> None:
    """Found by the fuzz campaign: a flipped byte in a schema's text raised UnicodeDecodeError."""
    path = tmp_path / "scan.mcap"
    write_scan(path, "mcap-ros2", n_frames=1, width=4, height=3)
    data = path.read_bytes()
    assert b"Header header" in data
    path.write_bytes(data.replace(b"Header header", b"Header h\xe9ader"))
    with pytest.raises(
        RecordingFormatError, match=r"scan.mcap: cannot parse the message definition of .*utf-8"
    ):
        open_recording(path)
