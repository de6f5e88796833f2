"""The one class vocabulary every layer shares: which class names are structure (removed from
evaluation), background (never a reference's candidate, a support surface) and floor."""

from __future__ import annotations

#: removed from the GT (and, by name, from the prediction) before evaluation: the paper removes
#: walls, floor, ceiling, doors, windows and vents; Replica adds its other structural labels
STRUCTURAL_CLASSES: tuple[str, ...] = (
    "wall", "floor", "ceiling", "door", "window", "vent", "beam", "pillar", "stair", "wall-plug",
    "wall-cabinet-frame", "blinds", "curtain-rod", "undefined", "background", "frame",
)

#: map objects of these classes are background: never a candidate, a support surface
BACKGROUND_CLASSES: frozenset[str] = frozenset(
    {"floor", "wall", "ceiling", "rug", "carpet", "mat", "door", "window", "background"})

#: the floor plane is fitted to objects of these classes
FLOOR_CLASSES: frozenset[str] = frozenset({"floor", "ground", "rug", "carpet", "mat", "floor mat"})


def is_structural(label: str, classes=STRUCTURAL_CLASSES) -> bool:
    """`label` is one of `classes`, or a hyphenated compound of one ("wall-plug", "floor-mat")."""
    name = str(label).strip().lower().replace("_", "-")
    return any(name == c or name.startswith(c + "-") or name.endswith("-" + c) for c in classes)
