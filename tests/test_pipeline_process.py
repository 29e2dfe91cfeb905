"""The process-wide settings ``cellscan.pipeline`` makes on import."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

POOL = "import cellscan.pipeline, pyarrow as pa; print(pa.default_memory_pool().backend_name)"


@pytest.mark.parametrize(("preset", "expected"), [(None, "system"), ("jemalloc", "jemalloc")])
def test_arrow_gets_the_system_allocator_unless_the_user_chose_one(preset: str | None, expected: str) -> None:
    env = {k: v for k, v in os.environ.items() if k != "ARROW_DEFAULT_MEMORY_POOL"}
    if preset is not None:
        env["ARROW_DEFAULT_MEMORY_POOL"] = preset
    out = subprocess.run([sys.executable, "-c", POOL], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expected


def test_the_cli_process_reads_frames_on_the_system_allocator() -> None:
    # The console script imports cellscan.pipeline.cli, so the pipeline package comes first.
    code = "import cellscan.pipeline.cli, pyarrow as pa; print(pa.default_memory_pool().backend_name)"
    env = {k: v for k, v in os.environ.items() if k != "ARROW_DEFAULT_MEMORY_POOL"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "system"
