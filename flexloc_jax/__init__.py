"""flexloc_jax: pose-aware multimodal localization (FlexLoc, IROS 2024) in JAX/Flax."""

__version__ = "0.1.0"
