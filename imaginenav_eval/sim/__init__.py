"""The grid-mesh simulator: procedural houses, a triangle mesh, a headless renderer, an agent."""

# Bump when a change of the generator changes the houses a seed gives; split files record it.
GENERATOR_VERSION = "grid-house-1"
