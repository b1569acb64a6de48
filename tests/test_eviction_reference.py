"""The static-shape ``evict3r_official`` equals the dynamic-shape reference of the procedure (list compaction)."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, stream
from evict3r_jax.budgets import Budget
from lively import lively_params
from reference_evict3r import OfficialReference

T = 13


@functools.lru_cache(maxsize=None)
def setup():
    cfg = config.tiny()
    params = lively_params(cfg, seed=7)
    frames = np.random.default_rng(5).random((T, 42, 56, 3), dtype=np.float32)
    return cfg, params, frames, stream.make_step(cfg, policy="evict3r_official", collect=tuple(range(cfg.depth)))


@pytest.mark.parametrize("p", [0.1, 0.3, 0.5, 0.8])
@pytest.mark.parametrize("temp", [0.5, 1.5, 1e-4])
def test_static_retained_sets_equal_dynamic_reference(p, temp):
    if temp == 1e-4 and p != 0.3:
        pytest.skip("the sharp temperature is run at one budget")
    cfg, params, frames, step_fn = setup()
    n = cfg.tokens_per_frame(42, 56)
    ref = OfficialReference(params, cfg, T, p, temp)
    state = stream.init_state(cfg, (42, 56), capacity_frames=T + 1, policy="evict3r_official",
                              budget=Budget.fraction(p, T), temp=temp)
    emptied = False
    for i in range(T):
        ref_layers = ref.step(i, frames[i])
        out, state = step_fn(params, state, jnp.asarray(frames[i]))
        np.testing.assert_allclose(np.asarray(out["layers"]), ref_layers, rtol=1e-4, atol=1e-4)
        valid = np.asarray(state.kv.valid)
        ids = np.asarray(state.kv.frame_id) * n + np.asarray(state.kv.token_id)
        for layer in range(cfg.depth):
            ours = np.sort(ids[layer][valid[layer]])
            np.testing.assert_array_equal(ours, ref.ids[layer], err_msg=f"frame {i} layer {layer}")
            emptied |= len(ours) == 0
    if temp == 1e-4:
        assert emptied  # the sharp allocation empties a layer, protected tokens included (spec D.6)
