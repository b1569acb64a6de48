"""--memory / --budget auto: the largest eviction budget whose compiled step (XLA's memory analysis: parameters,
state, outputs not aliased to it, temporaries) fits a limit; on the CPU, whose compiler reports the same analysis."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from evict3r_jax import config as config_lib
from evict3r_jax import model, stream
from evict3r_jax.budgets import Budget
from evict3r_jax.runner import memory
from evict3r_jax.runner.options import RunError, RunOptions, check_options, resolve_options

HW = (28, 28)
WINDOW = 1


@pytest.fixture(scope="module")
def tiny():
    cfg = config_lib.tiny()
    step_fn = stream.make_step(cfg, policy="evict3r")
    params = model.abstract_params(cfg)
    frame = jax.ShapeDtypeStruct((*HW, 3), jnp.float32)
    states = {}

    def state_for(tokens: int):
        if tokens not in states:
            states[tokens] = jax.eval_shape(lambda: stream.init_state(
                cfg, HW, policy="evict3r", budget=Budget.tokens(tokens), window=WINDOW, horizon_frames=16))
        return states[tokens]

    compiled = {}  # by capacity: each compiled once per module

    def footprint_of(state) -> memory.Footprint:
        capacity = state.kv.valid.shape[-1]
        if capacity not in compiled:
            compiled[capacity] = memory.step_footprint(step_fn, params, state, frame)
        return compiled[capacity]

    lowest = memory.protected_tokens(cfg.tokens_per_frame(*HW), WINDOW)
    fixed = memory.tree_bytes(params) + memory.tree_bytes(frame)
    return state_for, footprint_of, lowest, fixed


def test_footprint_holds_the_parameters_the_state_and_temporaries(tiny):
    state_for, footprint_of, lowest, _ = tiny
    f = footprint_of(state_for(lowest))
    assert f.temporaries > 0 and f.capacity == state_for(lowest).kv.valid.shape[-1]
    # The donated state is written in place: the total is the arguments plus the temporaries plus the few
    # outputs that are new (depth, points, stats), not a second copy of the state.
    assert f.parameters + f.cache + f.temporaries <= f.total < f.parameters + 2 * f.cache + f.temporaries


@pytest.mark.slow  # 3-5 compiles of the tiny step
@pytest.mark.parametrize("headroom_over_lowest", [0.3, 3.0])
def test_fitted_budget_fits_and_one_token_more_does_not(tiny, headroom_over_lowest):
    state_for, footprint_of, lowest, fixed = tiny
    base = footprint_of(state_for(lowest))
    limit = int(base.total + headroom_over_lowest * base.cache)
    tokens, chosen, compiles = memory.fit_budget(state_for, footprint_of, lowest, limit, fixed)
    assert tokens > lowest and compiles <= 6
    assert chosen == footprint_of(state_for(tokens)) and chosen.total <= limit
    assert footprint_of(state_for(tokens + 1)).total > limit  # a larger capacity, over the limit


def test_an_impossible_limit_is_refused(tiny):
    state_for, footprint_of, lowest, fixed = tiny
    limit = footprint_of(state_for(lowest)).total - 1
    tokens, f, compiles = memory.fit_budget(state_for, footprint_of, lowest, limit, fixed)
    assert tokens == lowest - 1 and f.total > limit and compiles == 1
    message = str(memory.refusal(limit, "--memory 1MB", lowest, f, "float32", 518))
    assert "hard-protected" in message and "--dtype bfloat16" in message and "--size" in message


@pytest.mark.parametrize("options, culprit", [
    (RunOptions(memory="lots"), "--memory lots"),
    (RunOptions(memory="4000tok"), "--memory 4000tok"),
    (RunOptions(memory="20GB", budget="0.3"), "leave out --budget 0.3"),
    (RunOptions(memory="20GB", capacity_frames=8), "--capacity-frames 8"),
    (RunOptions(budget="auto", policy="none"), "--policy none"),
])
def test_memory_options_are_checked(options, culprit):
    with pytest.raises(RunError, match=culprit):
        check_options(options)


def test_memory_alone_means_budget_auto_and_dtype_auto_is_float32_on_cpu():
    resolved = resolve_options(RunOptions(memory="20GB"))
    assert resolved.budget == "auto" and resolved.dtype == ("float32" if jax.default_backend() == "cpu"
                                                            else "bfloat16")
    assert resolve_options(RunOptions(dtype="bfloat16")).dtype == "bfloat16"
    assert memory.parse_memory("1.5GiB") == int(1.5 * 2**30)


def test_auto_limit_is_the_free_memory_less_the_margin():
    limit, where = memory.auto_limit(jax.devices()[0])
    free, _ = memory.free_memory(jax.devices()[0])
    assert limit == int(free * (1 - memory.AUTO_MARGIN)) and "less 10%" in where
