"""dinloc-jax: D-InLoc++ indoor visual localization in dynamic environments, in JAX."""

__version__ = "0.1.0"
