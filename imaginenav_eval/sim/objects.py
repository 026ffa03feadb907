"""Object categories and their box models (the 6 ObjectNav targets plus distractors).

A model is a list of parts ``(lo, hi, material_slot)`` in the object's local frame: origin at the
centre of its floor footprint, +y is the object's FRONT (the side facing into the room when it
stands against a wall), z up from the floor. ``material_slot`` is a material name, or a family
name ("fabric", "wood") that each instance resolves to its own variant, so several instances of
one category look different (instance-image-goal navigation needs that). Families: see
:data:`imaginenav_eval.sim.materials.FAMILIES`.
"""

from __future__ import annotations

# The 6 ObjectNav goal categories of Habitat's ObjectNav challenge, in a fixed order.
GOAL_CATEGORIES = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")
DISTRACTOR_CATEGORIES = ("table", "cabinet", "counter", "shelf", "desk", "bathtub", "sink", "wardrobe")
# Semantic category index: 0 = background/structure (floor, walls, ceiling), then these.
CATEGORIES = ("background",) + GOAL_CATEGORIES + DISTRACTOR_CATEGORIES
CATEGORY_INDEX = {name: i for i, name in enumerate(CATEGORIES)}
# The perception classes (``collect-frames``, ``train perception``): the semantic categories above at
# their own indices, then the structure split by the height of the surface a pixel sees (floor z = 0,
# ceiling z = WALL_HEIGHT, wall in between: walls, door jambs and lintels). "background" then marks
# only pixels that see nothing.
STRUCTURE_CLASSES = ("floor", "wall", "ceiling")
PERCEPTION_CLASSES = CATEGORIES + STRUCTURE_CLASSES


def _legs(w, d, h, t=0.05, inset=0.02, mat="wood"):
    xs = (-w / 2 + inset, w / 2 - inset - t)
    ys = (-d / 2 + inset, d / 2 - inset - t)
    return [((x, y, 0.0), (x + t, y + t, h), mat) for x in xs for y in ys]


def model(category: str, size: tuple[float, float] | None = None):
    """Parts of ``category``; ``size`` = (width, depth) overrides the default footprint."""
    if category == "chair":
        w, d = size or (0.46, 0.46)
        return _legs(w, d, 0.43, t=0.04) + [
            ((-w / 2, -d / 2, 0.43), (w / 2, d / 2, 0.48), "fabric"),
            ((-w / 2, -d / 2, 0.48), (w / 2, -d / 2 + 0.06, 0.95), "wood"),
        ]
    if category == "bed":
        w, d = size or (1.6, 2.05)
        return [
            ((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.30), "wood"),
            ((-w / 2 + 0.03, -d / 2 + 0.1, 0.30), (w / 2 - 0.03, d / 2 - 0.03, 0.52), "linen_white"),
            ((-w / 2 + 0.03, -d / 2 + 0.75, 0.52), (w / 2 - 0.03, d / 2 - 0.03, 0.56), "fabric"),
            ((-w / 2 + 0.15, -d / 2 + 0.15, 0.52), (w / 2 - 0.15, -d / 2 + 0.5, 0.64), "linen_white"),
            ((-w / 2, -d / 2, 0.0), (w / 2, -d / 2 + 0.08, 1.05), "wood"),
        ]
    if category == "plant":
        w, d = size or (0.42, 0.42)
        r = min(w, d) / 2
        return [
            ((-r * 0.6, -r * 0.6, 0.0), (r * 0.6, r * 0.6, 0.32), "pot"),
            ((-r, -r, 0.32), (r, r, 0.75), "leaves"),
            ((-r * 0.8, -r * 0.8, 0.75), (r * 0.8, r * 0.8, 1.05), "leaves"),
            ((-r * 0.45, -r * 0.45, 1.05), (r * 0.45, r * 0.45, 1.25), "leaves"),
        ]
    if category == "toilet":
        w, d = size or (0.42, 0.68)
        return [
            ((-0.17, -d / 2 + 0.2, 0.0), (0.17, d / 2 - 0.05, 0.38), "ceramic_white"),
            ((-w / 2, -d / 2 + 0.18, 0.38), (w / 2, d / 2, 0.43), "ceramic_white"),
            ((-w / 2, -d / 2, 0.0), (w / 2, -d / 2 + 0.2, 0.80), "ceramic_white"),
        ]
    if category == "tv_monitor":
        w, d = size or (1.0, 0.25)
        return [
            ((-0.12, -0.06, 0.0), (0.12, 0.06, 0.08), "frame"),
            ((-0.03, -0.03, 0.08), (0.03, 0.03, 0.14), "frame"),
            ((-w / 2, -0.05, 0.14), (w / 2, 0.0, 0.14 + 0.58 * w), "frame"),
            ((-w / 2 + 0.02, 0.0, 0.16), (w / 2 - 0.02, 0.01, 0.12 + 0.58 * w), "screen"),
        ]
    if category == "sofa":
        w, d = size or (2.0, 0.9)
        return [
            ((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.42), "fabric"),
            ((-w / 2, -d / 2, 0.42), (w / 2, -d / 2 + 0.22, 0.88), "fabric"),
            ((-w / 2, -d / 2, 0.42), (-w / 2 + 0.2, d / 2, 0.62), "fabric"),
            ((w / 2 - 0.2, -d / 2, 0.42), (w / 2, d / 2, 0.62), "fabric"),
        ]
    if category == "table":
        w, d = size or (1.4, 0.85)
        return _legs(w, d, 0.72) + [((-w / 2, -d / 2, 0.72), (w / 2, d / 2, 0.76), "wood")]
    if category == "desk":
        w, d = size or (1.2, 0.6)
        return _legs(w, d, 0.72) + [
            ((-w / 2, -d / 2, 0.72), (w / 2, d / 2, 0.76), "wood"),
            ((w / 2 - 0.45, -d / 2 + 0.02, 0.2), (w / 2 - 0.02, d / 2 - 0.02, 0.72), "wood"),
        ]
    if category == "cabinet":
        w, d = size or (1.0, 0.45)
        return [((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.55), "wood")]
    if category == "counter":
        w, d = size or (2.2, 0.62)
        return [
            ((-w / 2, -d / 2, 0.0), (w / 2, d / 2 - 0.05, 0.88), "wood_light"),
            ((-w / 2, -d / 2, 0.88), (w / 2, d / 2, 0.92), "stone_counter"),
        ]
    if category == "shelf":
        w, d = size or (0.9, 0.38)
        parts = [
            ((-w / 2, -d / 2, 0.0), (-w / 2 + 0.03, d / 2, 1.85), "wood"),
            ((w / 2 - 0.03, -d / 2, 0.0), (w / 2, d / 2, 1.85), "wood"),
            ((-w / 2, -d / 2, 0.0), (w / 2, -d / 2 + 0.02, 1.85), "wood"),
        ]
        for z in (0.0, 0.45, 0.9, 1.35, 1.82):
            parts.append(((-w / 2 + 0.03, -d / 2, z), (w / 2 - 0.03, d / 2, z + 0.03), "wood"))
        return parts
    if category == "bathtub":
        w, d = size or (1.7, 0.75)
        return [
            ((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.12), "ceramic_white"),
            ((-w / 2, -d / 2, 0.12), (w / 2, -d / 2 + 0.08, 0.55), "ceramic_white"),
            ((-w / 2, d / 2 - 0.08, 0.12), (w / 2, d / 2, 0.55), "ceramic_white"),
            ((-w / 2, -d / 2 + 0.08, 0.12), (-w / 2 + 0.08, d / 2 - 0.08, 0.55), "ceramic_white"),
            ((w / 2 - 0.08, -d / 2 + 0.08, 0.12), (w / 2, d / 2 - 0.08, 0.55), "ceramic_white"),
        ]
    if category == "sink":
        w, d = size or (0.6, 0.48)
        return [
            ((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.78), "wood_light"),
            ((-w / 2, -d / 2, 0.78), (w / 2, d / 2, 0.86), "ceramic_white"),
            ((-0.03, -d / 2, 0.86), (0.03, -d / 2 + 0.15, 1.0), "metal"),
        ]
    if category == "wardrobe":
        w, d = size or (1.2, 0.6)
        return [
            ((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 2.0), "wood"),
            ((-0.01, d / 2, 0.9), (0.01, d / 2 + 0.02, 1.2), "metal"),
        ]
    raise KeyError(f"unknown object category {category!r}")


DEFAULT_SIZE = {c: None for c in CATEGORIES}


def rotate_parts(parts, rot: int, position):
    """Parts in world coordinates: rotate the local frame by ``rot`` × 90° (CCW) and translate.

    ``rot`` = 0 means the object's front (+y local) faces world +y; 1 faces −x, 2 faces −y,
    3 faces +x.
    """
    # plain float arithmetic (the house generator calls this thousands of times per house;
    # numpy's per-call overhead on two-element arrays was most of its time)
    px, py, pz = position
    r = rot % 4
    out = []
    for lo, hi, mat in parts:
        if r == 0:
            wx, wy = (lo[0], hi[0]), (lo[1], hi[1])
        elif r == 1:
            wx, wy = (-lo[1], -hi[1]), (lo[0], hi[0])
        elif r == 2:
            wx, wy = (-lo[0], -hi[0]), (-lo[1], -hi[1])
        else:
            wx, wy = (lo[1], hi[1]), (-lo[0], -hi[0])
        out.append(
            (
                (px + min(wx), py + min(wy), pz + lo[2]),
                (px + max(wx), py + max(wy), pz + hi[2]),
                mat,
            )
        )
    return out


def footprint(parts) -> tuple[float, float, float, float, float]:
    """(x0, y0, x1, y1, height) bounding the world-coordinate parts."""
    los = [p[0] for p in parts]
    his = [p[1] for p in parts]
    return (float(min(v[0] for v in los)), float(min(v[1] for v in los)),
            float(max(v[0] for v in his)), float(max(v[1] for v in his)), float(max(v[2] for v in his)))
