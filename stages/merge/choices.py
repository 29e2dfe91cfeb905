"""Merge methods and rule names, in a module without heavy imports so the CLI can offer them."""

from __future__ import annotations

from typing import Literal, get_args

Method = Literal["cylinder", "append", "append_range", "tsdf"]
METHODS: tuple[Method, ...] = get_args(Method)
Neighbours = Literal["axis", "cylinder"]
NEIGHBOURS: tuple[Neighbours, ...] = get_args(Neighbours)
Gate = Literal["point", "ray", "hybrid"]
GATES: tuple[Gate, ...] = get_args(Gate)
