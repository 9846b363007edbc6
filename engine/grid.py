"""Sweeps: an experiment's grid of config values, expanded into grid points.

A grid maps config fields to lists of values; a *grid point* is the overrides one run applies
over the experiment's config (the config's overrides first, then the point). Two ways to span it:

* ``product``: every combination of the listed values, the fields in the grid's order, the last
  one varying fastest;
* ``one_at_a_time`` (an ablation: one knob at a time around the defaults): the *default point*
  ``{}`` (the experiment's config itself) first and once, then each listed value of each field
  alone, ``{field: value}``, the other fields at the config. A listed value equal to the
  config's is the default point already, so it is not run again.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Any


class GridMode(StrEnum):
    PRODUCT = "product"
    ONE_AT_A_TIME = "one_at_a_time"


DEFAULT_POINT: dict[str, Any] = {}  # one_at_a_time's reference: the experiment's config, unchanged


def _off_default(grid: Mapping[str, Sequence[Any]], base: Mapping[str, Any]) -> dict[str, list[Any]]:
    return {field: [v for v in values if v != base[field]] for field, values in grid.items()}


def grid_size(grid: Mapping[str, Sequence[Any]], mode: GridMode, base: Mapping[str, Any]) -> int:
    """How many points ``grid_points`` spans, without spanning them (a product may be huge)."""
    if not grid:
        return 1
    if mode == GridMode.PRODUCT:
        return math.prod(len(values) for values in grid.values())
    return 1 + sum(len(values) for values in _off_default(grid, base).values())


def grid_points(grid: Mapping[str, Sequence[Any]], mode: GridMode, base: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The grid's points in order (see the module's docstring); ``[{}]`` for no grid. ``base``
    is the experiment's config (every field), which one_at_a_time's values are compared with."""
    if not grid:
        return [dict(DEFAULT_POINT)]
    if mode == GridMode.PRODUCT:
        return [dict(zip(grid, combination, strict=True)) for combination in itertools.product(*grid.values())]
    points = [dict(DEFAULT_POINT)]
    for field, values in _off_default(grid, base).items():
        points += [{field: v} for v in values]
    return points
