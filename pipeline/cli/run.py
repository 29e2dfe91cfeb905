"""``cellscan run``: a recording to a report, every stage with its defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from cellscan.pipeline.cli.ingest import print_ingest, settings_from
from cellscan.pipeline.cli.merge import print_merge
from cellscan.pipeline.cli.options import (
    config_option,
    force_option,
    library_errors,
    recording_argument,
    workspace_option,
)
from cellscan.pipeline.cli.report import print_report, reference_option, report_settings, with_report_options


@click.command("run")
@recording_argument
@workspace_option
@reference_option
@config_option
@with_report_options
@force_option
@library_errors
def run_command(
    recording: Path, ws: Path, reference: Path | None, config: Path | None, force: bool, **opts: Any
) -> None:
    """Run every stage from RECORDING to the report into WS, in dependency order.

    Stages whose code, parameters and inputs are unchanged are skipped.

    \b
    Example:
      cellscan run scan_a -o ws --reference part_a.stl --part-pose 1.1,0,0,0,0,0
    """
    from cellscan.pipeline.config import load_config
    from cellscan.pipeline.runner import run_pipeline

    if reference is None:
        raise click.UsageError("--reference is required")
    printers = {"ingest": print_ingest, "merge": print_merge, "report": print_report}
    run_pipeline(
        ws,
        "report",
        {"ingest": settings_from(load_config(config)), "report": report_settings(config, opts)},
        {"recording": recording, "reference": reference},
        force=force,
        done=lambda run: printers[run.stage](run, ws),
    )
