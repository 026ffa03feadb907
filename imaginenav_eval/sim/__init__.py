"""The grid-mesh simulator: procedural houses, a triangle mesh, a headless renderer, an agent."""

# Bump when a change of the generator changes the houses a seed gives; split files record it.
GENERATOR_VERSION = "grid-house-1"

# The camera of the paper's Habitat-Web data (HFOV 79°, 0.88 m) and Habitat's depth sensor range.
HFOV_DEG = 79.0
CAMERA_HEIGHT = 0.88
DEPTH_RANGE = (0.5, 5.0)
