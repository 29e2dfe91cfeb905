"""Ingest benchmark: frames per second and peak memory for 848x480 16UC1 from a ROS 2 MCAP bag.

Peer: reading and deserialising the same depth messages with rosbags alone (the floor any ingest
built on it pays), measured in the same run. Peak memory is the child process's max RSS, for 300 and
900 frames: it must stay flat because ingest streams frames in row groups.

Run: ``make bench`` (or ``python -m tests.bench.ingest_bench --out FILE``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .machine import machine_info

BENCH_DIR = Path(__file__).resolve().parents[2] / "bench" / "work"

CHILD_INGEST = """
import sys, time
from pathlib import Path
from cellscan.stages.ingest import IngestSettings, ingest
t0 = time.perf_counter()
summary = ingest(Path(sys.argv[1]), IngestSettings(), Path(sys.argv[2]))
dt = time.perf_counter() - t0
print(summary.counts["frames"], dt, int(open('/proc/self/status').read().split('VmHWM:')[1].split()[0]))
"""

CHILD_ROSBAGS = """
import sys, time
from pathlib import Path
import numpy as np
from rosbags.highlevel import AnyReader
t0 = time.perf_counter()
n = 0
with AnyReader([Path(sys.argv[1])]) as reader:
    conns = [c for c in reader.connections if c.topic == sys.argv[2]]
    for conn, _, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        np.frombuffer(msg.data, dtype="<u2").reshape(msg.height, msg.width)
        n += 1
dt = time.perf_counter() - t0
print(n, dt, int(open('/proc/self/status').read().split('VmHWM:')[1].split()[0]))
"""


def recording(frames: int) -> Path:
    """Generate (once) the synthetic 848x480 ROS 2 MCAP bag of ``frames`` frames."""
    from cellscan.recordings.sim.synthetic import PlaneScanSpec, write_plane_scan

    path = BENCH_DIR / f"plane_848x480_{frames}"
    if not (path / "metadata.yaml").exists():
        BENCH_DIR.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        write_plane_scan(path, PlaneScanSpec(frames=frames), "ros2-mcap")
        print(f"generated {path} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return path


def child(code: str, *args: str) -> tuple[int, float, float]:
    """Run a measurement in a fresh interpreter: (frames, seconds, peak RSS MiB)."""
    out = subprocess.run([sys.executable, "-c", code, *args], check=True, capture_output=True, text=True)
    frames, seconds, rss_kib = out.stdout.split()
    return int(frames), float(seconds), int(rss_kib) / 1024


def measure(frames: int) -> dict[str, float]:
    """Measure ingest and the rosbags floor on one recording."""
    from cellscan.recordings.sim.synthetic import DEPTH_TOPIC

    path = recording(frames)
    n_peer, t_peer, rss_peer = child(CHILD_ROSBAGS, str(path), DEPTH_TOPIC)
    with tempfile.TemporaryDirectory() as out:
        n, t, rss = child(CHILD_INGEST, str(path), out)
    assert n == n_peer == frames, (n, n_peer, frames)
    return {
        "frames": frames,
        "ingest_fps": round(n / t, 1),
        "ingest_peak_rss_mib": round(rss, 1),
        "rosbags_read_fps": round(n_peer / t_peer, 1),
        "rosbags_read_peak_rss_mib": round(rss_peer, 1),
        "ingest_over_rosbags_time_ratio": round(t / t_peer, 2),
        "recording_mib": round(sum(p.stat().st_size for p in path.iterdir()) / 2**20, 1),
    }


def main() -> None:
    """Run the benchmark and write the results file."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, nargs="+", default=[300, 900])
    args = parser.parse_args()
    rows = [measure(n) for n in args.frames]
    result = {
        "benchmark": "ingest 848x480 16UC1 from a ROS 2 MCAP bag",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "measured": machine_info(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for row in rows:
        print(
            f"{row['frames']:>5} frames: ingest {row['ingest_fps']} fps, "
            f"peak {row['ingest_peak_rss_mib']} MiB | rosbags read alone {row['rosbags_read_fps']} fps, "
            f"peak {row['rosbags_read_peak_rss_mib']} MiB | "
            f"time ratio ingest/rosbags {row['ingest_over_rosbags_time_ratio']}"
        )


if __name__ == "__main__":
    main()
