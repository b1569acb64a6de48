"""Registering frozen-shape state containers as JAX pytrees."""

import dataclasses

import jax


def pytree_dataclass(cls):
    """A dataclass whose every field is a pytree child (arrays), so it passes through jit, vmap and scan."""
    cls = dataclasses.dataclass(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=fields, meta_fields=[])
