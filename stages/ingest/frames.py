"""Stream depth frames into ``frames.parquet`` in row groups, never holding the recording in memory."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cellscan.recordings.formats.depth import valid_pixels
from cellscan.stages.ingest.errors import IngestError

FRAMES_SCHEMA = pa.schema(
    [
        ("index", pa.int32()),
        ("source_index", pa.int32()),
        ("stamp_ns", pa.int64()),
        ("log_time_ns", pa.int64()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("encoding", pa.string()),
        ("dtype", pa.string()),
        ("valid_pixels", pa.int32()),
        ("depth", pa.binary()),
    ]
)
ROW_GROUP = 16  # frames per row group: bounds memory at ~16 frames (13 MB at 1280x720 uint16)


@dataclass
class FrameWriter:
    """Writes accepted depth frames and counts the ones it skips.

    Depth is stored losslessly as the raw little-endian array bytes; the Parquet column is
    zstd-compressed.
    """

    path: Path
    stamps: list[int] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    encodings: set[str] = field(default_factory=set)
    _rows: list[dict[str, object]] = field(default_factory=list)
    _writer: pq.ParquetWriter | None = None

    def __enter__(self) -> FrameWriter:
        self._writer = pq.ParquetWriter(self.path, FRAMES_SCHEMA, compression="zstd", compression_level=3)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self._flush()
        assert self._writer is not None
        self._writer.close()

    def _skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def add(
        self, source_index: int, stamp: int, log_time: int, depth: np.ndarray, encoding: str, where: str
    ) -> bool:
        """Add a frame unless it has no measurement or a stamp not after the previous one."""
        valid = valid_pixels(depth)
        if valid == 0:
            self._skip("nan" if depth.dtype.kind == "f" and np.isnan(depth).all() else "no_valid_pixels")
            return False
        if self.stamps and stamp == self.stamps[-1]:
            self._skip("duplicate_stamp")
            return False
        if self.stamps and stamp < self.stamps[-1]:
            self._skip("non_monotonic_stamp")
            return False
        kinds = {"u" if e != "32FC1" else "f" for e in self.encodings}
        if kinds and kinds != {depth.dtype.kind}:
            raise IngestError(
                f"{where}: depth encoding changes to {encoding} from {sorted(self.encodings)}; expected one"
            )
        self.encodings.add(encoding)
        little = depth.astype(depth.dtype.newbyteorder("<"), copy=False)
        self._rows.append(
            {
                "index": len(self.stamps),
                "source_index": source_index,
                "stamp_ns": stamp,
                "log_time_ns": log_time,
                "width": depth.shape[1],
                "height": depth.shape[0],
                "encoding": encoding,
                "dtype": "uint16" if depth.dtype.kind == "u" else "float32",
                "valid_pixels": valid,
                "depth": little.tobytes(),
            }
        )
        self.stamps.append(stamp)
        if len(self._rows) >= ROW_GROUP:
            self._flush()
        return True

    def _flush(self) -> None:
        if self._rows and self._writer is not None:
            self._writer.write_table(pa.Table.from_pylist(self._rows, schema=FRAMES_SCHEMA))
            self._rows.clear()


def read_depth(row: dict[str, object]) -> np.ndarray:
    """Decode one ``frames.parquet`` row's depth back to its (height, width) array.

    ``row["depth"]`` is the column's bytes, or an Arrow buffer of them (a view, no copy: the array
    then keeps the record batch it came from alive).
    """
    dtype = np.dtype("<u2") if row["dtype"] == "uint16" else np.dtype("<f4")
    data = row["depth"]
    assert isinstance(data, bytes | pa.Buffer)
    return np.frombuffer(data, dtype=dtype).reshape(int(str(row["height"])), int(str(row["width"])))
