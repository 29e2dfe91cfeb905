"""Options and helpers shared by every cellscan command."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from cellscan.pipeline.errors import PipelineError
from cellscan.recordings.errors import RecordingError
from cellscan.reports.errors import ReportsError
from cellscan.stages.errors import StageError

if TYPE_CHECKING:  # the runner imports every stage; commands import it when they run
    from cellscan.pipeline.runner import StageRun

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
        except OSError as exc:  # the disk, not the input: full, read-only, gone
            where = exc.filename if exc.filename is not None else "cellscan"
            raise click.ClickException(f"{where}: {exc.strerror or exc}") from exc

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


def result_line(label: str, wrote: str, path: Path | str) -> None:
    """Print ``<label>: <what was written> -> <path>``, the one shape of a command's result."""
    echo(f"{label}: {wrote} -> {path}")


def print_result(run: StageRun, wrote: str, path: Path, *more: str, label: str | None = None) -> None:
    """Print a stage's outcome: its warnings and notes, then its result line and any ``more`` lines.

    A stage the runner skipped says so first; its result is still printed, from the manifest it kept, so
    a rerun still shows what the workspace holds.

    Args:
        run: What :func:`cellscan.pipeline.runner.run_stage` returned.
        wrote: What the stage wrote, e.g. ``5 frames 32x24, ...``.
        path: Where it wrote it.
        more: Further result lines, printed as they are.
        label: The line's label (default: the stage's name).
    """
    if run.skipped:
        echo(f"{run.stage}: up to date, skipped (use --force to rerun)")
    for warning in run.manifest.get("warnings", []):
        warn(warning)
    for note in run.manifest.get("notes", []):
        echo(f"note: {note}")
    result_line(label or run.stage, wrote, path)
    for line in more:
        echo(line)
