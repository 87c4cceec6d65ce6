"""deviloc-jax: DeViLoc (CVPR 2024) semi-dense 2D-3D matching for visual localization, in JAX/Flax."""

__version__ = "0.1.0"
