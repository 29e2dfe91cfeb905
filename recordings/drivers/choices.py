"""Replay paces, in a module without heavy imports so the CLI can offer them."""

from __future__ import annotations

from typing import Literal, get_args

ReplayPace = Literal["recorded", "fast"]
REPLAY_PACES: tuple[ReplayPace, ...] = get_args(ReplayPace)
