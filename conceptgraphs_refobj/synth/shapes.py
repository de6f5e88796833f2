"""Parametric furniture built from boxes and cylinders (trimesh), metres, z up, base at z=0.

Every builder takes a `variant` dict of sizes so that two models of one class
differ (a "different chair of similar size"), and paints each part a colour so
meshes carry real vertex colours. Shapes are deliberately not rotationally
symmetric where real furniture is not (chair backs, one-armed sofas, desk
drawers), so a pose can be judged without a symmetry ambiguity.
"""

from __future__ import annotations

import numpy as np
import trimesh

Color = tuple[int, int, int]


def _box(size, center, color: Color) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=size)
    m.apply_translation(center)
    m.visual.face_colors = np.tile([*color, 255], (len(m.faces), 1))
    return m


def _cyl(radius, height, center, color: Color, sections: int = 16) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_translation(center)
    m.visual.face_colors = np.tile([*color, 255], (len(m.faces), 1))
    return m


def _join(parts) -> trimesh.Trimesh:
    mesh = trimesh.util.concatenate(parts)
    return mesh


def chair(seat=0.45, depth=0.45, seat_h=0.45, back_h=0.45, leg=0.04, arms=False,
          color: Color = (120, 80, 50)) -> trimesh.Trimesh:
    t = 0.04
    parts = [_box((seat, depth, t), (0, 0, seat_h), color)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (seat / 2 - leg / 2), sy * (depth / 2 - leg / 2)
            parts.append(_box((leg, leg, seat_h), (x, y, seat_h / 2), color))
    parts.append(_box((seat, t, back_h), (0, depth / 2 - t / 2, seat_h + back_h / 2), color))
    if arms:
        for sx in (-1, 1):
            parts.append(_box((t, depth, t), (sx * (seat / 2 - t / 2), 0, seat_h + 0.22), color))
            parts.append(_box((t, t, 0.22), (sx * (seat / 2 - t / 2), -depth / 2 + t, seat_h + 0.11), color))
    return _join(parts)


def table(width=1.2, depth=0.7, height=0.75, leg=0.06, drawer=True, color: Color = (150, 110, 70)):
    t = 0.04
    parts = [_box((width, depth, t), (0, 0, height - t / 2), color)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box((leg, leg, height - t), (sx * (width / 2 - leg / 2), sy * (depth / 2 - leg / 2), (height - t) / 2), color))
    if drawer:  # a drawer block under one end breaks the 180 degree symmetry
        parts.append(_box((width * 0.3, depth * 0.9, 0.18), (width * 0.3, 0, height - t - 0.09), (110, 80, 50)))
    return _join(parts)


def sofa(width=1.9, depth=0.85, seat_h=0.42, back_h=0.45, arm_left=True, arm_right=False,
         color: Color = (70, 90, 140)):
    parts = [_box((width, depth, seat_h), (0, 0, seat_h / 2), color),
             _box((width, 0.2, back_h), (0, depth / 2 - 0.1, seat_h + back_h / 2), color)]
    if arm_left:
        parts.append(_box((0.2, depth, 0.25), (-width / 2 + 0.1, 0, seat_h + 0.125), color))
    if arm_right:
        parts.append(_box((0.2, depth, 0.25), (width / 2 - 0.1, 0, seat_h + 0.125), color))
    return _join(parts)


def cabinet(width=0.8, depth=0.45, height=1.1, handle_side=1, color: Color = (200, 200, 190)):
    parts = [_box((width, depth, height), (0, 0, height / 2), color),
             _box((0.03, 0.03, 0.25), (handle_side * width * 0.35, -depth / 2 - 0.015, height * 0.6), (60, 60, 60)),
             _box((width * 1.05, depth * 1.05, 0.03), (0, 0, height + 0.015), (90, 70, 50))]
    return _join(parts)


def shelf(width=0.9, depth=0.35, height=1.6, n_shelves=4, color: Color = (180, 150, 110)):
    t = 0.03
    parts = [_box((t, depth, height), (-width / 2 + t / 2, 0, height / 2), color),
             _box((t, depth, height), (width / 2 - t / 2, 0, height / 2), color),
             _box((width, t, height), (0, depth / 2 - t / 2, height / 2), color)]
    for k in range(n_shelves):
        z = 0.05 + k * (height - 0.1) / max(n_shelves - 1, 1)
        parts.append(_box((width, depth, t), (0, 0, z), color))
    # a box of books on one shelf end
    parts.append(_box((0.25, depth * 0.8, 0.22), (-width * 0.25, 0, 0.05 + 0.11 + t / 2), (160, 40, 40)))
    return _join(parts)


def stool(radius=0.18, height=0.6, color: Color = (90, 60, 40)):
    parts = [_cyl(radius, 0.04, (0, 0, height - 0.02), color)]
    for k in range(3):
        a = 2 * np.pi * k / 3
        parts.append(_box((0.03, 0.03, height - 0.04), (0.7 * radius * np.cos(a), 0.7 * radius * np.sin(a), (height - 0.04) / 2), color))
    parts.append(_box((0.02, radius * 1.2, 0.02), (0.0, 0.0, height * 0.35), color))  # one foot bar
    return _join(parts)


def lamp(base=0.25, height=1.5, arm=0.35, color: Color = (220, 210, 160)):
    parts = [_cyl(base / 2, 0.04, (0, 0, 0.02), (50, 50, 50)),
             _cyl(0.015, height, (0, 0, height / 2), (50, 50, 50)),
             _box((arm, 0.03, 0.03), (arm / 2, 0, height), (50, 50, 50)),
             _cyl(0.14, 0.2, (arm, 0, height - 0.1), color)]
    return _join(parts)


def bed(width=1.5, length=2.0, height=0.5, head_h=0.5, color: Color = (230, 230, 240)):
    parts = [_box((width, length, height), (0, 0, height / 2), color),
             _box((width, 0.08, height + head_h), (0, length / 2 - 0.04, (height + head_h) / 2), (120, 90, 60)),
             _box((width * 0.35, 0.35, 0.12), (-width * 0.22, length / 2 - 0.3, height + 0.06), (250, 250, 250))]
    return _join(parts)


def desk(width=1.4, depth=0.7, height=0.74, color: Color = (160, 120, 80)):
    t = 0.035
    parts = [_box((width, depth, t), (0, 0, height - t / 2), color),
             _box((0.42, depth * 0.95, height - t), (width / 2 - 0.21, 0, (height - t) / 2), color),  # drawer tower
             _box((t, depth * 0.95, height - t), (-width / 2 + t / 2, 0, (height - t) / 2), color),  # panel leg
             _box((width * 0.6, t, 0.3), (-0.1, depth / 2 - t, height - 0.2), color)]  # modesty panel
    return _join(parts)


def clutter(kind: str, size, color: Color, sections: int = 16) -> trimesh.Trimesh:
    """A small object standing on z = 0: the clutter of every synthetic scene and map.

    'box' / 'book': a box of extents `size`; 'cup': a cylinder, `size` = (radius, height),
    `sections` around; 'ball': a sphere of radius `size` (an icosphere, 2 subdivisions);
    'plant': a pot, `size` = (radius, height), `color` its colour, under green leaves (a ball
    of the pot's height, `sections` around the pot). Callers draw the sizes and colours."""
    if kind == "plant":
        radius, height = size
        pot = clutter("cup", (radius, height), color, sections)
        leaves = trimesh.creation.icosphere(subdivisions=1, radius=height)
        leaves.apply_translation((0, 0, 2 * height))
        leaves.visual.face_colors = np.tile([40, 140, 50, 255], (len(leaves.faces), 1))
        return trimesh.util.concatenate([pot, leaves])
    if kind == "cup":
        m = trimesh.creation.cylinder(radius=size[0], height=size[1], sections=sections)
    elif kind == "ball":
        m = trimesh.creation.icosphere(subdivisions=2, radius=size)
    elif kind in ("box", "book"):
        m = trimesh.creation.box(extents=size)
    else:
        raise KeyError(f"unknown clutter '{kind}'; known: ball, book, box, cup, plant")
    m.apply_translation((0, 0, -m.bounds[0][2]))
    m.visual.face_colors = np.tile([*color, 255], (len(m.faces), 1))
    return m


BUILDERS = {
    "chair": chair, "table": table, "sofa": sofa, "cabinet": cabinet, "shelf": shelf,
    "stool": stool, "lamp": lamp, "bed": bed, "desk": desk,
}


def build(kind: str, **variant) -> trimesh.Trimesh:
    """Build a parametric model by class name; unknown names raise KeyError listing the known ones."""
    try:
        fn = BUILDERS[kind]
    except KeyError:
        raise KeyError(f"unknown shape '{kind}'; known: {sorted(BUILDERS)}") from None
    return fn(**variant)
