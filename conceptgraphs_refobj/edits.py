"""Applying a `RefineReport` to a list of objects: the one code path behind saved maps
(`io.mapfile.apply_report`, dicts of numpy arrays) and live host lists (`io.live.apply_in_place`,
open3d clouds). They differ only in how one object's geometry is written, which an *editor*
says (`place`, `cut`); the order of the edits is here:

1. the rest of every split segment is cut from its object, before that object's points are
   replaced: a copy holding only the rest's points, its id derived from the source's;
2. every placement's points and colours replace its object's geometry (a box of the same kind,
   `n_points` when present); no key is added, none removed;
3. (saved maps only) absorbed fragments are removed by the caller;
4. the rests are appended at the end of the list, in placement order (`append_rests`), so no
   other object's index moves.
"""

from __future__ import annotations

import uuid
from typing import Protocol

import numpy as np


class Editor(Protocol):
    def place(self, obj, points: np.ndarray, colors: np.ndarray) -> None: ...

    def cut(self, obj, index: np.ndarray): ...


def write_placements(objects: list, report, editor: Editor) -> list[tuple[object, object]]:
    """Steps 1 and 2 on `objects`, in place; returns (decision, rest object) to append. A
    placement on a rest (`rest_of`) is written on the rest's copy."""
    on_rest = {d.rest_of: d for d in report.placements if d.rest_of is not None}
    rests = [(d, editor.cut(objects[d.object_index], np.asarray(d.rest_index, dtype=np.int64)))
             for d in report.placements if d.rest_of is None and d.rest_index is not None and len(d.rest_index)]
    for d in report.placements:
        if d.rest_of is None:
            editor.place(objects[d.object_index], d.points, d.colors)
    for d, new in rests:
        placed = on_rest.get(d.object_index)
        if placed is not None:
            editor.place(new, placed.points, placed.colors)
    return rests


def append_rests(objects: list, rests: list[tuple[object, object]]) -> dict[int, int]:
    """Step 4: {source object index: the rest's new index}."""
    out = {}
    for d, new in rests:
        out[d.object_index] = len(objects)
        objects.append(new)
    return out


def derived_id(old, tag: str):
    """A new object's id, derived deterministically from its source's (same type)."""
    if isinstance(old, uuid.UUID):
        return uuid.uuid5(old, f"refobj-{tag}")
    if isinstance(old, (int, np.integer)) and not isinstance(old, bool):
        return old                        # integer counters are the host's to assign; kept
    return f"{old}-{tag}"
