"""The eviction's C++ selection (kernels/cpu_select.cc) against the sort it replaces on the CPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import eviction
from evict3r_jax.kernels import cpu_select

pytestmark = pytest.mark.skipif(not cpu_select.available(), reason="CPU kernels' library not built")

_sorted = jax.jit(eviction.sorted_keep)
_select = jax.jit(cpu_select.keep)
# Floats the sort's comparator treats specially: -0 equals 0, NaNs equal each other and sort above +inf.
_AWKWARD = np.array([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, np.nan, -np.nan, 0.5, 1e-30, -1e-30], np.float32)


def _case(rng, layers, slots, ties):
    valid = rng.random((layers, slots)) < rng.uniform(0.2, 1.0)
    order = rng.integers(-3, 6, (layers, slots)).astype(np.int32)
    order[0, 0] = np.iinfo(np.int32).min          # its negation wraps, in jnp and in the kernel alike
    rank_class = rng.integers(-1, 3, (layers, slots)).astype(np.int32)
    priority = (rng.choice(_AWKWARD, (layers, slots)) if ties else rng.normal(size=(layers, slots))).astype(np.float32)
    target = rng.integers(-2, slots + 3, (layers,)).astype(np.int32)   # below zero and above the slots too
    return valid, order, rank_class, priority, target


@pytest.mark.parametrize("ties", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_selection_keeps_the_sorts_set(ties):
    rng = np.random.default_rng(7 if ties else 8)
    for _ in range(60):
        args = _case(rng, int(rng.integers(1, 5)), int(rng.integers(1, 400)), ties)
        np.testing.assert_array_equal(np.asarray(_select(*args)), np.asarray(_sorted(*args)))


def test_selection_keeps_exactly_the_target_when_enough_slots_are_valid():
    rng = np.random.default_rng(3)
    valid = np.ones((3, 500), bool)
    priority = rng.choice(np.array([0.0, 1.0], np.float32), (3, 500))   # mostly ties: the index decides
    args = (valid, np.zeros((3, 500), np.int32), np.zeros((3, 500), np.int32), priority,
            np.array([0, 137, 500], np.int32))
    kept = np.asarray(_select(*args))
    assert kept.sum(1).tolist() == [0, 137, 500]
    np.testing.assert_array_equal(kept, np.asarray(_sorted(*args)))


def test_evict_uses_the_selection_under_jit_and_vmap():
    """``evict`` (the stream's entry point) equals the sort vmapped over sweep members, as in a budget sweep."""
    rng = np.random.default_rng(5)
    members = [_case(rng, 3, 257, ties=True) for _ in range(4)]
    stacked = [jnp.asarray(np.stack(parts)) for parts in zip(*members)]
    got = jax.jit(jax.vmap(eviction.evict))(*stacked)
    want = np.stack([np.asarray(_sorted(*m)) for m in members])
    np.testing.assert_array_equal(np.asarray(got), want)
    assert "evict3r_evict_select" in jax.jit(eviction.evict).lower(*members[0]).as_text()
