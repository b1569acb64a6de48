"""evict3r-jax: StreamVGGT streaming 3D reconstruction in JAX with a hard, user-chosen KV-cache bound."""

__version__ = "0.1.0"
