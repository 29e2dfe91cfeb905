"""Options and helpers shared by every cellscan command."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import click

from cellscan.pipeline.errors import PipelineError
from cellscan.recordings.errors import RecordingError
from cellscan.reports.errors import ReportsError
from cellscan.stages.errors import StageError

F = TypeVar("F", bound=Callable[..., Any])
LIBRARY_ERRORS = (PipelineError, RecordingError, ReportsError, StageError)

workspace_option = click.option(
    "-o",
    "--workspace",
    "ws",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Workspace folder of the run; each stage writes WS/<stage>/.",
)
config_option = click.option(
    "-c",
    "--config",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Cell configuration file (TOML): topics, robot, hand-eye, part pose.",
)
force_option = click.option("--force", is_flag=True, help="Rerun the stage even if its inputs are unchanged.")


def recording_argument(func: F) -> F:
    """The RECORDING argument: a bag file, an MCAP file or a ROS 2 bag folder."""
    return click.argument("recording", type=click.Path(exists=True, path_type=Path))(func)


def library_errors(func: F) -> F:
    """Turn cellscan's library errors into one-line CLI errors (exit 1) at the CLI boundary."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except LIBRARY_ERRORS as exc:
            raise click.ClickException(str(exc)) from exc

    return wrapper  # type: ignore[return-value]


def quiet() -> bool:
    """True when -q was given."""
    return logging.getLogger("cellscan").getEffectiveLevel() > logging.INFO


@contextmanager
def progress_bar(label: str) -> Iterator[Callable[[int, int], None]]:
    """Yield a (done, total) callback that drives a progress bar on stderr (hidden with -q)."""
    bar: Any = None
    shown = 0

    def update(done: int, total: int) -> None:
        nonlocal bar, shown
        if quiet() or not sys.stderr.isatty():
            return
        if bar is None:
            bar = click.progressbar(length=total, label=label, file=sys.stderr)
            bar.__enter__()
        bar.length = max(total, done)
        bar.update(done - shown)
        shown = done

    try:
        yield update
    finally:
        if bar is not None:
            bar.__exit__(None, None, None)


def echo(message: str) -> None:
    """Print a result line unless -q was given."""
    if not quiet():
        click.echo(message)


def warn(message: str) -> None:
    """Print a warning to stderr (shown even with -q)."""
    click.secho(f"warning: {message}", fg="yellow", err=True)
