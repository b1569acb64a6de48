"""Registering frozen-shape state containers as JAX pytrees, and the bytes a tree holds."""

import dataclasses

import jax
import numpy as np


def pytree_dataclass(cls):
    """A dataclass whose every field is a pytree child (arrays), so it passes through jit, vmap and scan."""
    cls = dataclasses.dataclass(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=fields, meta_fields=[])


def tree_bytes(tree) -> int:
    """Bytes of every leaf (arrays or ShapeDtypeStructs: nothing is read or allocated)."""
    return sum(int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize for leaf in jax.tree_util.tree_leaves(tree))
