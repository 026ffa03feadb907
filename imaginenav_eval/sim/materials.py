"""Procedural materials: tiling textures for floors, walls, ceilings and furniture.

Every house uses the same deterministic material library (built once per process); rooms and
objects pick materials from it by name, so RGB carries the cues a CNN or a VLM would use:
wooden floors and warm paint in living rooms, tiles in bathrooms and kitchens, carpet in
bedrooms, fabric colours on sofas and beds, white ceramic toilets, green plants.
"""

from __future__ import annotations

import functools

import numpy as np

TEX = 64  # texture size in pixels (square, tiled)


def _noise(rng, scale: int, size: int = TEX) -> np.ndarray:
    """Smooth tileable value noise in [0, 1] (bilinear upsampling of a periodic grid)."""
    g = rng.random((scale, scale))
    t = np.arange(size) * scale / size
    i0 = np.floor(t).astype(int)
    f = t - i0
    i1 = (i0 + 1) % scale
    f = f * f * (3 - 2 * f)
    a = g[i0][:, i0] * (1 - f)[None, :] + g[i0][:, i1] * f[None, :]
    b = g[i1][:, i0] * (1 - f)[None, :] + g[i1][:, i1] * f[None, :]
    return a * (1 - f)[:, None] + b * f[:, None]


def _rgb(color, shade: np.ndarray) -> np.ndarray:
    c = np.asarray(color, np.float64)[None, None, :]
    return np.clip(c * shade[..., None], 0, 255)


def _plain(rng, color, amount=0.06):
    return _rgb(color, 1.0 + amount * (_noise(rng, 8) - 0.5) * 2 + 0.03 * (rng.random((TEX, TEX)) - 0.5))


def _planks(rng, color, n=4):
    y = np.arange(TEX)[:, None] * np.ones((1, TEX))
    plank = (y * n // TEX).astype(int)
    shade = 1.0 + 0.12 * (rng.random(n)[plank] - 0.5)
    grain = 0.10 * (_noise(rng, 16) - 0.5) + 0.05 * np.sin(np.arange(TEX)[None, :] / 3.0 + plank * 1.7)
    shade = shade + grain
    shade[(y % (TEX // n)) == 0] *= 0.65  # gaps
    return _rgb(color, shade)


def _tiles(rng, color, n=4, grout=(200, 200, 200)):
    idx = np.arange(TEX)
    tile = TEX // n
    line = (idx % tile) < 2
    mask = line[:, None] | line[None, :]
    shade = 1.0 + 0.05 * (_noise(rng, 8) - 0.5)
    img = _rgb(color, shade)
    img[mask] = np.asarray(grout, np.float64) * 0.85
    return img


def _checker(rng, c1, c2, n=4):
    idx = np.arange(TEX) * n // TEX
    m = (idx[:, None] + idx[None, :]) % 2 == 0
    img = np.where(m[..., None], np.asarray(c1, float), np.asarray(c2, float))
    return np.clip(img * (1.0 + 0.04 * (_noise(rng, 8)[..., None] - 0.5)), 0, 255)


def _carpet(rng, color):
    return _rgb(color, 0.9 + 0.2 * _noise(rng, 32) + 0.12 * (rng.random((TEX, TEX)) - 0.5))


def _stripes(rng, c1, c2, n=8):
    x = np.arange(TEX) * n // TEX
    m = (x % 2 == 0)[None, :] * np.ones((TEX, 1), bool)
    img = np.where(m[..., None], np.asarray(c1, float), np.asarray(c2, float))
    return np.clip(img * (1.0 + 0.03 * (_noise(rng, 8)[..., None] - 0.5)), 0, 255)


def _leaves(rng, tint=(1.0, 1.0, 1.0)):
    n = _noise(rng, 16)
    spots = rng.random((TEX, TEX))
    g = np.stack([40 + 60 * n, 110 + 90 * n, 35 + 30 * n], -1) * np.asarray(tint)[None, None, :]
    g[spots > 0.93] = (150, 200, 90)
    g[spots < 0.05] = (20, 60, 20)
    return g


def _screen(rng):
    img = np.zeros((TEX, TEX, 3)) + np.asarray((18, 20, 26), float)
    n = _noise(rng, 4)
    img += (n[..., None] * np.asarray((30, 40, 70)))  # faint reflection
    img[:2, :] = img[-2:, :] = img[:, :2] = img[:, -2:] = (5, 5, 5)
    return img


def _fabric(rng, color):
    x = np.arange(TEX)
    weave = 0.06 * ((x[:, None] + x[None, :]) % 4 < 2)
    return _rgb(color, 0.92 + weave + 0.1 * _noise(rng, 16))


# name -> (generator, args); the order fixes the texture-array layer of each material.
_SPECS: list[tuple[str, str, tuple]] = [
    # floors
    ("floor_wood_oak", "planks", ((168, 122, 78),)),
    ("floor_wood_dark", "planks", ((105, 70, 45),)),
    ("floor_tile_white", "tiles", ((225, 225, 220), 4)),
    ("floor_tile_blue", "tiles", ((120, 160, 190), 6)),
    ("floor_checker", "checker", ((230, 230, 225), (60, 60, 65), 4)),
    ("floor_carpet_beige", "carpet", ((190, 170, 140),)),
    ("floor_carpet_grey", "carpet", ((130, 130, 140),)),
    ("floor_concrete", "plain", ((150, 150, 148), 0.15)),
    # walls
    ("wall_cream", "plain", ((232, 220, 190),)),
    ("wall_sage", "plain", ((170, 190, 160),)),
    ("wall_sky", "plain", ((165, 190, 220),)),
    ("wall_rose", "plain", ((215, 175, 175),)),
    ("wall_white", "plain", ((238, 238, 235),)),
    ("wall_tile_white", "tiles", ((236, 240, 240), 5, (170, 180, 180))),
    ("wall_stripes", "stripes", ((215, 205, 175), (195, 180, 150), 6)),
    ("wall_grey", "plain", ((175, 175, 180),)),
    ("ceiling", "plain", ((245, 245, 240), 0.03)),
    # furniture
    ("wood_light", "planks", ((190, 150, 100), 2)),
    ("wood_medium", "planks", ((140, 95, 60), 2)),
    ("wood_dark", "planks", ((80, 55, 40), 2)),
    ("fabric_red", "fabric", ((170, 50, 45),)),
    ("fabric_blue", "fabric", ((50, 80, 150),)),
    ("fabric_green", "fabric", ((70, 120, 70),)),
    ("fabric_grey", "fabric", ((120, 120, 125),)),
    ("fabric_yellow", "fabric", ((210, 175, 60),)),
    ("linen_white", "fabric", ((235, 232, 225),)),
    ("ceramic_white", "plain", ((245, 245, 245), 0.02)),
    ("metal", "plain", ((160, 165, 170), 0.1)),
    ("black_plastic", "plain", ((35, 35, 38), 0.1)),
    ("screen", "screen", ()),
    ("leaves", "leaves", ()),
    ("terracotta", "plain", ((180, 90, 60),)),
    ("stone_counter", "plain", ((90, 90, 95), 0.2)),
    # per-instance variants of plants and screens (appended: earlier layers keep their index)
    ("leaves_dark", "leaves", ((0.55, 0.75, 0.7),)),
    ("leaves_yellow", "leaves", ((1.15, 1.0, 0.55),)),
    ("pot_blue", "plain", ((60, 90, 150),)),
    ("pot_white", "plain", ((230, 228, 220), 0.04)),
    ("frame_silver", "plain", ((170, 172, 178), 0.06)),
    ("frame_white", "plain", ((225, 225, 228), 0.04)),
]

_GENERATORS = {
    "plain": _plain,
    "planks": _planks,
    "tiles": _tiles,
    "checker": _checker,
    "carpet": _carpet,
    "stripes": _stripes,
    "leaves": _leaves,
    "screen": _screen,
    "fabric": _fabric,
}

MATERIAL_NAMES: tuple[str, ...] = tuple(name for name, _, _ in _SPECS)
MATERIAL_INDEX: dict[str, int] = {name: i for i, name in enumerate(MATERIAL_NAMES)}

# What each room type may use (floor options, wall options).
ROOM_MATERIALS = {
    "living_room": (("floor_wood_oak", "floor_wood_dark", "floor_carpet_beige"),
                    ("wall_cream", "wall_stripes", "wall_sage")),
    "kitchen": (("floor_tile_white", "floor_checker", "floor_tile_blue"),
                ("wall_white", "wall_tile_white", "wall_sky")),
    "bedroom": (("floor_carpet_beige", "floor_carpet_grey", "floor_wood_oak"), ("wall_sky", "wall_rose", "wall_sage")),
    "bathroom": (("floor_tile_blue", "floor_tile_white", "floor_checker"), ("wall_tile_white", "wall_white")),
    "hallway": (("floor_wood_dark", "floor_concrete", "floor_wood_oak"), ("wall_grey", "wall_white", "wall_cream")),
    "office": (("floor_carpet_grey", "floor_wood_dark"), ("wall_grey", "wall_white", "wall_sky")),
    "dining_room": (("floor_wood_oak", "floor_wood_dark"), ("wall_cream", "wall_rose", "wall_stripes")),
}

# Material families: an object part whose material is a family name gets the instance's own
# pick, so instances of one category look different (instance-image-goal navigation needs that).
FAMILIES = {
    "fabric": ("fabric_red", "fabric_blue", "fabric_green", "fabric_grey", "fabric_yellow"),
    "wood": ("wood_light", "wood_medium", "wood_dark"),
    "leaves": ("leaves", "leaves_dark", "leaves_yellow"),
    "pot": ("terracotta", "pot_blue", "pot_white"),
    "frame": ("black_plastic", "frame_silver", "frame_white"),
}


@functools.lru_cache(maxsize=1)
def texture_stack() -> np.ndarray:
    """All material textures as a (L, TEX, TEX, 3) uint8 array, deterministic."""
    layers = []
    for i, (name, gen, args) in enumerate(_SPECS):
        rng = np.random.default_rng(1000 + i)
        img = _GENERATORS[gen](rng, *args)
        layers.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    out = np.stack(layers)
    out.setflags(write=False)
    return out
