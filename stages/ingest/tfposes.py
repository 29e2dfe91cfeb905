"""Poses from the recorded transform tree: the /tf and /tf_static chain from the base to the camera."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.formats.tf import Edge, TransformBuffer
from cellscan.stages.ingest.errors import IngestError


@dataclass(frozen=True)
class TfPoses:
    """Poses looked up in a transform tree at the frames' robot-clock stamps.

    Attributes:
        inside: Mask of the stamps every edge of the chain covers.
        base_T_camera: At the covered stamps, shape (n, 4, 4).
        base_T_flange: At the covered stamps; None when the chain does not pass the flange frame.
        flange_T_camera: The constant hand-eye, when given or when the chain below the flange is static.
        hand_eye_source: Where ``flange_T_camera`` came from (or why there is none).
        chain: The chain's frames, ``base -> ... -> camera``.
        missing: By edge (``parent -> child``), how many stamps it does not cover.
    """

    inside: np.ndarray
    base_T_camera: np.ndarray
    base_T_flange: np.ndarray | None
    flange_T_camera: np.ndarray | None
    hand_eye_source: str
    chain: str
    missing: dict[str, int]


def _frames(base: str, chain: list[tuple[Edge, bool]]) -> list[str]:
    frames = [base]
    for edge, inverted in chain:
        frames.append(edge.parent if inverted else edge.child)
    return frames


def tf_poses(
    buffer: TransformBuffer,
    base: str,
    flange: str,
    camera: str,
    flange_T_camera: np.ndarray | None,
    at: np.ndarray,
    where: str,
) -> TfPoses:
    """Look up ``base_T_camera`` (and ``base_T_flange`` where the chain has it) at stamps ``at``.

    With a given hand-eye the tree supplies ``base_T_flange``; otherwise a static part of the chain from
    the flange frame to the camera is the hand-eye, and any other chain is composed whole.

    Raises:
        IngestError: An end of the chain is not in the tree, or the ends are not connected.
    """
    target = flange if flange_T_camera is not None else camera
    for frame, option in (
        (base, "--base-frame"),
        (target, "--flange-frame" if target == flange else "--camera-frame"),
    ):
        if frame not in buffer.frames:
            raise IngestError(
                f"{where}: frame {frame} is not in the transform tree (frames: "
                f"{', '.join(sorted(buffer.frames)) or 'none'}); name the chain's end with {option}"
            )
    try:
        chain = buffer.chain(base, target)
    except RecordingError as exc:
        raise IngestError(f"{where}: {exc}") from exc
    frames = _frames(base, chain)
    if flange_T_camera is not None:
        inside, flange_poses, missing = buffer.lookup(base, flange, at)
        return TfPoses(
            inside,
            flange_poses @ flange_T_camera,
            flange_poses,
            flange_T_camera,
            "settings",
            " -> ".join(frames),
            missing,
        )
    hand_eye: np.ndarray | None = None
    base_T_flange: np.ndarray | None = None
    source = f"none: /tf reaches {camera} without a static chain from {flange}"
    inside, base_T_camera, missing = buffer.lookup(base, camera, at)
    if flange in frames:
        below = chain[frames.index(flange) :]
        if all(edge.static and not inverted for edge, inverted in below):
            hand_eye = buffer.lookup(flange, camera, np.zeros(1, dtype=np.int64))[1][0]
            source = f"/tf_static {flange} -> {camera}"
        base_T_flange = buffer.lookup(base, flange, at[inside])[1]
        if hand_eye is not None:
            # Composed like the joint path, so both give bit-identical poses from the same transforms.
            base_T_camera = base_T_flange @ hand_eye
    return TfPoses(inside, base_T_camera, base_T_flange, hand_eye, source, " -> ".join(frames), missing)
