"""The class table shared by every model, map and search: 11 terrain classes.

The index of a class is its label value in masks, maps and datasets. `LANDING_PRIORITY`
lists the landable classes best first (the paper's section 4.5: paved > hard land > grass > sand).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass


@dataclass(frozen=True)
class TerrainClass:
    index: int
    name: str
    landable: bool
    rgb: tuple[int, int, int]  # colour used in previews and colour-coded masks


CLASSES: tuple[TerrainClass, ...] = (
    TerrainClass(0, "void", False, (0, 0, 0)),
    TerrainClass(1, "paved", True, (128, 128, 128)),
    TerrainClass(2, "hard_land", True, (150, 100, 50)),
    TerrainClass(3, "grass", True, (60, 180, 60)),
    TerrainClass(4, "sand", True, (230, 210, 140)),
    TerrainClass(5, "water", False, (30, 90, 200)),
    TerrainClass(6, "vegetation", False, (20, 100, 20)),
    TerrainClass(7, "building", False, (200, 60, 60)),
    TerrainClass(8, "vehicle", False, (240, 160, 0)),
    TerrainClass(9, "person", False, (255, 0, 255)),
    TerrainClass(10, "obstacle", False, (255, 255, 0)),
)

NUM_CLASSES = len(CLASSES)
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
CLASS_INDEX: dict[str, int] = {c.name: c.index for c in CLASSES}

VOID, PAVED, HARD_LAND, GRASS, SAND, WATER, VEGETATION, BUILDING, VEHICLE, PERSON, OBSTACLE = range(
    NUM_CLASSES
)

# Landable classes, best first.
LANDING_PRIORITY: tuple[int, ...] = (PAVED, HARD_LAND, GRASS, SAND)
LANDABLE: frozenset[int] = frozenset(LANDING_PRIORITY)


def class_table_digest() -> str:
    """A short digest of names and order; models carry it so a mismatched table is refused."""
    text = ",".join(CLASS_NAMES)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def priority_rank(index: int) -> int:
    """0 for the best landable class, increasing; len(LANDING_PRIORITY) for non-landable."""
    try:
        return LANDING_PRIORITY.index(index)
    except ValueError:
        return len(LANDING_PRIORITY)
