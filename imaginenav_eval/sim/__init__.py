"""The grid-mesh simulator: procedural houses, a triangle mesh, a headless renderer, an agent."""

# Bump when a change of the generator changes the houses a seed gives; split files record it.
GENERATOR_VERSION = "grid-house-1"

# House presets (``generate_house(seed, preset=...)``, ``house_generator.PRESETS`` holds their
# parameters): the directory of their scene ids (``grid/house_NNNNNN.glb``,
# ``grid-large/house_NNNNNN.glb``) and their generator versions. "large" runs the same generator
# code with other parameters, so a change of that code bumps both versions.
HOUSE_PRESETS = ("standard", "large")
SCENE_DIRS = {"standard": "grid", "large": "grid-large"}
GENERATOR_VERSIONS = {"standard": GENERATOR_VERSION, "large": "grid-house-large-1"}


def check_preset(preset) -> str:
    """``preset`` if it names a house preset, else ValueError with one line naming the choices."""
    if preset not in HOUSE_PRESETS:
        raise ValueError(f"unknown house preset {preset!r}; choose {' or '.join(HOUSE_PRESETS)}")
    return preset


def generator_version(preset: str = "standard") -> str:
    """The generator version of ``preset``'s houses (what split and episode files record)."""
    return GENERATOR_VERSIONS[check_preset(preset)]

# The camera of the paper's Habitat-Web data (HFOV 79°, 0.88 m) and Habitat's depth sensor range.
HFOV_DEG = 79.0
CAMERA_HEIGHT = 0.88
DEPTH_RANGE = (0.5, 5.0)
