"""``cellscan inspect``: what a recording holds and what ingest would use."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cellscan.pipeline.cli.options import library_errors, recording_argument

if TYPE_CHECKING:
    from cellscan.recordings.formats.reader import Recording

EPOCH_2000_NS = 946_684_800 * 10**9  # stamps before this are a device clock, not wall time


def _time(ns: int) -> str:
    if ns >= EPOCH_2000_NS:
        return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")
    return f"{ns / 1e9:.3f} s (device clock)"


def describe(rec: Recording, verify: bool) -> dict[str, Any]:
    """Describe a recording as a JSON-ready dict."""
    from cellscan.recordings.formats.errors import RecordingContentError
    from cellscan.recordings.formats.topics import TopicOverrides, choose_topics

    read = rec.count(rec.topics) if verify else {}
    topics = [
        {"topic": t.name, "type": t.msgtype, "count": t.count, **({"read": read[t.name]} if verify else {})}
        for t in sorted(rec.topics.values(), key=lambda t: t.name)
    ]
    try:
        choice = choose_topics(rec, TopicOverrides())
        would_use: dict[str, Any] = dict(vars(choice).items())
        would_use["robot_model"] = (
            "/robot_description" if choice.robot_description else "built-in ABB IRB 2600-12/1.65"
        )
        would_use["depth_scale"] = choice.depth_units or "default for the encoding (16UC1/mono16: 0.001 m)"
    except RecordingContentError as exc:
        would_use = {"error": str(exc)}
    tree = _tf_tree(rec)
    if isinstance(would_use.get("depth"), str) and "error" not in would_use:
        would_use["poses"] = (
            "joint states"
            if would_use.get("joint_states")
            else "/tf"
            if would_use.get("tf")
            else "none (no joint states, no /tf)"
        )
    return {
        "path": str(rec.path),
        "format": rec.format,
        "start": _time(rec.start_ns),
        "end": _time(rec.end_ns),
        "duration_s": (rec.end_ns - rec.start_ns) / 1e9,
        "topics": topics,
        "ingest_would_use": would_use,
        "tf_tree": tree,
        "notes": rec.notes,
    }


def _tf_tree(rec: Recording) -> list[dict[str, Any]] | dict[str, str]:
    """The transform tree on /tf and /tf_static: each edge, static or dynamic, with its samples."""
    from cellscan.recordings.formats.errors import RecordingContentError
    from cellscan.recordings.formats.tf import TransformBuffer
    from cellscan.recordings.formats.topics import TF_TYPES

    topics = sorted(t.name for t in rec.topics.values() if t.msgtype in TF_TYPES)
    buffer = TransformBuffer()
    try:
        for message in rec.messages(topics):
            static = message.topic == "/tf_static"
            buffer.add_message(message.msg, static=static, where=f"{rec.path}: {message.topic}")
    except RecordingContentError as exc:
        return {"error": str(exc)}
    parents = {edge.child: edge.parent for edge in buffer.edges.values()}

    def depth(frame: str) -> int:
        n = 0
        while frame in parents and n <= len(parents):  # bounded: a loop must not hang inspect
            frame, n = parents[frame], n + 1
        return n

    # Root edges first, then down the tree, so the chain reads top to bottom.
    edges = sorted(buffer.edges.values(), key=lambda e: (depth(e.child), e.parent, e.child))
    return [
        {
            "parent": edge.parent,
            "child": edge.child,
            "static": edge.static,
            "samples": len(edge.stamps),
            "start": _time(int(edge.stamps[0])),
            "end": _time(int(edge.stamps[-1])),
        }
        for edge in edges
    ]


def _print_tree(tree: list[dict[str, Any]] | dict[str, str]) -> None:
    if isinstance(tree, dict):
        click.echo(f"transforms: {tree['error']}")
        return
    click.echo(f"transforms: {len(tree) or 'none'}")
    width = max((len(e["parent"]) + len(e["child"]) + 4 for e in tree), default=0)
    for e in tree:
        edge = f"{e['parent']} -> {e['child']}"
        if e["static"]:
            click.echo(f"  {edge:<{width}}  static")
        else:
            click.echo(f"  {edge:<{width}}  dynamic  {e['samples']} samples, {e['start']} .. {e['end']}")


def _print(info: dict[str, Any]) -> None:
    click.echo(f"recording: {info['path']}")
    click.echo(f"format:    {info['format']}")
    click.echo(f"span:      {info['start']} .. {info['end']} ({info['duration_s']:.3f} s)")
    click.echo(f"topics:    {len(info['topics'])}")
    width = max((len(t["type"]) for t in info["topics"]), default=4)
    for t in info["topics"]:
        count = "?" if t["count"] is None else str(t["count"])
        read = f" (read {t['read']})" if "read" in t else ""
        click.echo(f"  {count:>7}{read}  {t['type']:<{width}}  {t['topic']}")
    click.echo("ingest would use:")
    for key, value in info["ingest_would_use"].items():
        click.echo(f"  {key + ':':<19}{'none' if value is None else value}")
    _print_tree(info["tf_tree"])
    for note in info["notes"]:
        click.echo(f"note: {note}")


@click.command("inspect")
@recording_argument
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@click.option("--verify", is_flag=True, help="Read every message and compare with the index counts.")
@library_errors
def inspect_command(recording: Path, as_json: bool, verify: bool) -> None:
    """Show RECORDING's topics, types, counts, time span, and what ingest would use.

    \b
    Example:
      cellscan inspect scan.bag
      cellscan inspect rosbag2_folder/ --verify --json
    """
    from cellscan.recordings.formats.reader import open_recording

    with open_recording(recording) as rec:
        info = describe(rec, verify)
    if as_json:
        click.echo(json.dumps(info, indent=2))
    else:
        _print(info)
