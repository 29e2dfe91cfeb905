"""Ingest: read a recording and write frames, camera, joints and poses artefacts."""

from cellscan.stages.ingest.frames import FRAMES_SCHEMA, read_depth
from cellscan.stages.ingest.stage import IngestSettings, IngestSummary, ingest

__all__ = ["FRAMES_SCHEMA", "IngestSettings", "IngestSummary", "ingest", "read_depth"]
