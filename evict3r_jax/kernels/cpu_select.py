"""The eviction's selection on the CPU: cpu_select.cc called through the XLA FFI (built into the CPU kernels'
library with cpu_attention.cc, and off with it under ``EVICT3R_CPU_KERNEL=0``).

``keep(valid, order, rank_class, priority, target)`` is the set ``eviction.evict`` computes with a sort, by a
selection (std::nth_element) per layer: the same bits for any input (tested against the sort, ties included).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from evict3r_jax.kernels import cpu_attention


def available() -> bool:
    """Whether the library is built and registered (a C++ compiler was found and the kernels are not off)."""
    return cpu_attention.unavailable_reason() is None


def keep(valid: Bool[Array, "*rows c"], order: Int[Array, "*rows c"], rank_class: Int[Array, "*rows c"],
         priority: Float[Array, "*rows c"], target: Int[Array, "*rows"]) -> Bool[Array, "*rows c"]:
    """Each row's ``target`` best valid slots by (class, priority, order) descending, then the lower index."""
    call = jax.ffi.ffi_call(cpu_attention.TARGET_SELECT, jax.ShapeDtypeStruct(valid.shape, jnp.bool_),
                            vmap_method="broadcast_all")
    return call(valid.astype(jnp.bool_), order.astype(jnp.int32), rank_class.astype(jnp.int32),
                priority.astype(jnp.float32), target.astype(jnp.int32))
