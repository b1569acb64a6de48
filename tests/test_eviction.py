"""Eviction invariants that need no torch: budgets, sweeps, compilation, properties of the cache and policies."""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from evict3r_jax import cache, config, eviction, layers, model, stream, sweep
from evict3r_jax.budgets import Budget, plan_cache
from goldens import rel_err
from lively import lively_params

HW = (42, 56)
N = config.tiny().tokens_per_frame(*HW)  # 17


@functools.lru_cache(maxsize=None)
def tiny():
    cfg = config.tiny()
    return cfg, lively_params(cfg, seed=11)


def frames(n, seed=0):
    return np.random.default_rng(seed).random((n, *HW, 3), dtype=np.float32)


def retained(state):
    valid = np.asarray(state.kv.valid)
    ids = np.asarray(state.kv.frame_id) * N + np.asarray(state.kv.token_id)
    return [sorted(ids[l][valid[l]].tolist()) for l in range(valid.shape[0])]


# ------------------------------------------------------------------------------------------- the statistic
@functools.partial(jax.jit, static_argnames=("block",))
def blocked_and_materialised(q, k, v, allowed, block):
    w = layers.attention_weights(q, k, allowed[None])
    out, totals = layers.blocked_attention(q, k, v, allowed, block, True)
    return out, totals, jnp.einsum("hmc,hcd->hmd", w, v), w.mean(0).sum(0)


@settings(max_examples=30, deadline=None)
@given(blocks=st.sampled_from([1, 3]), seed=st.integers(0, 10_000), spread=st.floats(0.1, 2.0),
       keep=st.floats(0.05, 1.0))
def test_blocked_statistic_equals_materialised_softmax(blocks, seed, spread, keep):
    # spread <= 2 keeps logits within ~10, where float32 exp itself is good to ~1e-6 relative.
    r = np.random.default_rng(seed)
    h, m, d, block = 2, 7, 8, 8
    c = blocks * block
    q, k, v = (jnp.asarray(spread * r.normal(size=s), jnp.float32) for s in [(h, m, d), (h, c, d), (h, c, d)])
    allowed = jnp.asarray(r.random(c) < keep).at[0].set(True)
    out, totals, ref_out, ref_totals = blocked_and_materialised(q, k, v, allowed, block)
    np.testing.assert_allclose(totals, ref_totals, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out, ref_out, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(float(totals.sum()), m, rtol=1e-5)  # each query's probabilities sum to 1
    assert (np.asarray(totals)[~np.asarray(allowed)] == 0).all()


# ------------------------------------------------------------------------------------------- evict / slots
@settings(max_examples=60, deadline=None)
@given(c=st.integers(4, 40), data=st.data())
def test_evict_properties(c, data):
    r = np.random.default_rng(data.draw(st.integers(0, 10_000)))
    valid = r.random((2, c)) < data.draw(st.floats(0.1, 1.0))
    cls = r.integers(0, 3, (2, c))
    pri = r.normal(size=(2, c)).astype(np.float32)
    order = r.permutation(2 * c).reshape(2, c)
    target = np.array([data.draw(st.integers(0, c + 2)) for _ in range(2)])
    kept = np.asarray(eviction.evict(jnp.asarray(valid), jnp.asarray(order), jnp.asarray(cls),
                                     jnp.asarray(pri), jnp.asarray(target, jnp.int32)))
    for l in range(2):
        assert not (kept[l] & ~valid[l]).any()                       # only valid slots stay valid
        assert kept[l].sum() == min(valid[l].sum(), target[l])       # exactly the budget whenever over it
        hard = valid[l] & (cls[l] == 2)
        if target[l] >= hard.sum():
            assert kept[l][hard].all()                               # hard protection holds within budget
        # Everything kept ranks above everything evicted (class, then priority, then newer).
        rank = lambda j: (cls[l][j], pri[l][j], order[l][j])
        k_, e_ = np.where(kept[l])[0], np.where(valid[l] & ~kept[l])[0]
        if len(k_) and len(e_):
            assert min(rank(j) for j in k_) > max(rank(j) for j in e_)


@settings(max_examples=40, deadline=None)
@given(c=st.integers(1, 50), count=st.integers(1, 20), seed=st.integers(0, 999))
def test_free_slots_are_distinct_and_free(c, count, seed):
    valid = np.random.default_rng(seed).random(c) < 0.5
    slots = np.asarray(cache.free_slots(jnp.asarray(valid), count))
    real = slots[slots < c]
    assert len(set(real.tolist())) == len(real)                      # no slot written twice in a step
    assert not valid[real].any()
    assert len(real) == min(count, (~valid).sum())


# ------------------------------------------------------------------------------------------- budgets
def test_budget_at_or_above_all_tokens_equals_no_eviction():
    cfg, params = tiny()
    x = frames(6)
    ref = list(stream.run_stream(params, cfg, x, capacity_frames=6))
    for policy in ["evict3r", "window"]:  # the allocation and ranking variants share this code path
        outs = list(stream.run_stream(params, cfg, x, policy=policy, budget=Budget.tokens(6 * N)))
        assert all(int(o["stats"]["evicted"].sum()) == 0 for o in outs), policy
        for key in ["depth", "world_points", "pose_enc"]:
            assert rel_err(np.stack([o[key] for o in outs]), np.stack([o[key] for o in ref])) < 1e-5, policy


def test_cache_holds_the_budget_and_protects_frame_0():
    cfg, params = tiny()
    step_fn = stream.make_step(cfg, policy="evict3r")
    state = stream.init_state(cfg, HW, policy="evict3r", budget=Budget.tokens(3 * N), window=1)
    for i, f in enumerate(frames(10)):
        out, state = step_fn(params, state, jnp.asarray(f))
        kept = np.asarray(out["stats"]["valid_tokens"])
        assert kept.sum() <= cfg.depth * 3 * N                          # the total budget is a hard bound
        ids = retained(state)
        for l in range(cfg.depth):
            assert set(range(N)) <= set(ids[l])                          # frame 0 never leaves
            assert set(range(i * N, (i + 1) * N)) <= set(ids[l])         # window=1: the current frame stays
    assert int(out["stats"]["evicted"].sum()) > 0


def test_budget_errors_are_clear():
    cfg = config.tiny()
    with pytest.raises(ValueError, match="below the 34 hard-protected tokens"):
        stream.init_state(cfg, HW, policy="evict3r", budget=Budget.tokens(20), window=1)
    with pytest.raises(ValueError, match="needs the declared sequence length"):
        stream.init_state(cfg, HW, policy="evict3r_official", budget=Budget.tokens(100))
    with pytest.raises(ValueError, match="needs a budget"):
        stream.init_state(cfg, HW, policy="h2o")
    with pytest.raises(ValueError, match="not even two frames"):
        stream.init_state(cfg, HW, policy="evict3r", budget=Budget.bytes(1000))
    with pytest.raises(ValueError, match="unknown eviction policy"):
        stream.init_state(cfg, HW, policy="lru", budget=Budget.tokens(100))
    assert Budget.parse("0.3", horizon_frames=40) == Budget.fraction(0.3, 40)
    assert Budget.parse("2000tok") == Budget.tokens(2000)
    assert Budget.parse("2MiB") == Budget.bytes(2 * 2**20)
    with pytest.raises(ValueError, match="cannot read budget"):
        Budget.parse("lots")


def test_byte_budget_bounds_the_allocated_cache():
    cfg = config.tiny()
    for total in [60_000, 200_000]:
        state = stream.init_state(cfg, HW, policy="evict3r", budget=Budget.bytes(total))
        used = cache.cache_bytes(state)
        assert used["kv_keys_values"] + used["kv_metadata"] + used["eviction_scores"] <= total


def test_static_capacity_clipping_is_reported():
    cfg, params = tiny()
    # Capacity for 3 frames but a budget of 4 frames per layer: the allocation is clipped to C - N.
    step_fn = stream.make_step(cfg, policy="uniform")
    state = stream.init_state(cfg, HW, 3, policy="uniform", budget=Budget.tokens(2 * N))
    state.eviction.budget_total = jnp.float32(cfg.depth * 4 * N)
    for f in frames(4):
        out, state = step_fn(params, state, jnp.asarray(f))
    assert (np.asarray(out["stats"]["clipped"]) > 0).all()
    assert (np.asarray(out["stats"]["valid_tokens"]) == 2 * N).all()


# ------------------------------------------------------------------------------------------- sweeps
@pytest.mark.parametrize("layout", ["stacked", pytest.param("members", marks=pytest.mark.slow)])
def test_sweep_over_budgets_equals_a_loop_and_compiles_once_over_20_frames(layout):
    """Both layouts (vmapped at the largest capacity; members at their own) keep what each budget alone keeps."""
    cfg, params = tiny()
    budgets = [Budget.tokens(b * N) for b in (2, 3, 5, 8)]
    states = sweep.init_sweep(cfg, HW, "evict3r", budgets, layout=layout)
    assert sweep.is_members(states) == (layout == "members") and sweep.size(states) == len(budgets)
    own = [int(stream.init_state(cfg, HW, policy="evict3r", budget=b).kv.valid.shape[-1]) for b in budgets]
    assert sweep.capacities(states) == (own if layout == "members" else [max(own)] * len(budgets))
    step_all = sweep.make_sweep_step(cfg, "evict3r")
    x = frames(20)
    loop_steps = stream.make_step(cfg, policy="evict3r")
    # copies: the sweep's states are donated to its step
    loop_states = [jax.tree_util.tree_map(jnp.copy, sweep.unstack(states, i)) for i in range(len(budgets))]
    for t, f in enumerate(x):
        outs, states = step_all(params, states, jnp.asarray(f))
        if t < 8:  # the loop is the slow reference; compare its first 8 frames
            for i in range(len(budgets)):
                o, loop_states[i] = loop_steps(params, loop_states[i], jnp.asarray(f))
                assert retained(loop_states[i]) == retained(sweep.unstack(states, i))
                assert rel_err(o["depth"], outs["depth"][i]) < 1e-5
    assert step_all._cache_size() == 1
    kept = np.asarray(outs["stats"]["valid_tokens"]).sum(-1)
    assert kept.tolist() == sorted(kept.tolist())  # bigger budgets keep more


@pytest.mark.slow  # heavy; run with -m slow
def test_every_policy_in_one_program():
    cfg, params = tiny()
    policies = ["none", "evict3r", "uniform", "h2o", "random", "window"]
    budgets = [Budget.tokens(2 * N), Budget.tokens(3 * N)]
    # the layouts side by side in one program
    states = {p: sweep.init_sweep(cfg, HW, p, budgets, layout="stacked" if i % 2 else "members")
              for i, p in enumerate(policies)}
    step_all = sweep.make_multi_policy_step(cfg, policies)
    for f in frames(5):
        outs, states = step_all(params, states, jnp.asarray(f))
    assert step_all._cache_size() == 1
    for p in policies[1:]:
        assert (np.asarray(outs[p]["stats"]["valid_tokens"]) <= np.array([[2 * N], [3 * N]])).all(), p


@pytest.mark.parametrize("layout", ["stacked", "members"])
def test_sweep_of_independent_streams_equals_each_stream_alone(layout):
    """independent_frames: member i steps its own frame [K, h, w, 3] (no shared patch embedding)."""
    cfg, params = tiny()
    budgets = [Budget.tokens(2 * N), Budget.tokens(3 * N)]
    states = sweep.init_sweep(cfg, HW, "evict3r", budgets, layout=layout)
    alone = [jax.tree_util.tree_map(jnp.copy, sweep.unstack(states, i)) for i in range(2)]
    step_all = sweep.make_sweep_step(cfg, "evict3r", independent_frames=True)
    step_one = stream.make_step(cfg, policy="evict3r")
    streams = [frames(4, seed=1), frames(4, seed=2)]
    for t in range(4):
        outs, states = step_all(params, states, jnp.stack([jnp.asarray(s[t]) for s in streams]))
        for i in range(2):
            o, alone[i] = step_one(params, alone[i], jnp.asarray(streams[i][t]))
            assert rel_err(o["depth"], outs["depth"][i]) < 1e-5
            assert retained(alone[i]) == retained(sweep.unstack(states, i))


def test_sweep_layout_errors():
    cfg, _ = tiny()
    members = sweep.init_sweep(cfg, HW, "evict3r", [Budget.tokens(2 * N)], layout="members")
    with pytest.raises(ValueError, match="stacked layout"):
        sweep.shard_sweep(members, sweep.sweep_mesh())
    with pytest.raises(ValueError, match="sweep layout must be one of"):
        sweep.init_sweep(cfg, HW, "evict3r", [Budget.tokens(2 * N)], layout="side-by-side")
    with pytest.raises(ValueError, match="at least one budget"):
        sweep.init_sweep(cfg, HW, "evict3r", [])

def test_window_policy_keeps_anchor_and_latest_frames():
    cfg, params = tiny()
    step_fn = stream.make_step(cfg, policy="window")
    state = stream.init_state(cfg, HW, policy="window", budget=Budget.tokens(3 * N))
    for f in frames(7):
        out, state = step_fn(params, state, jnp.asarray(f))
    frames_kept = {i // N for i in retained(state)[0]}
    assert frames_kept == {0, 5, 6}


def test_retained_token_mask_for_pictures():
    cfg, params = tiny()
    step_fn = stream.make_step(cfg, policy="evict3r")
    state = stream.init_state(cfg, HW, policy="evict3r", budget=Budget.tokens(2 * N))
    for f in frames(4):
        out, state = step_fn(params, state, jnp.asarray(f))
    mask = np.asarray(cache.retained_token_mask(state.kv, 4, N))
    assert mask.shape == (cfg.depth, 4, N)
    assert mask[:, 0].all()  # frame 0
    np.testing.assert_array_equal(mask.sum((1, 2)), np.asarray(out["stats"]["valid_tokens"]))


def test_bf16_mode_against_float32():
    cfg, params = tiny()
    x = frames(4)
    ref = list(stream.run_stream(params, cfg, x, capacity_frames=4))
    outs = list(stream.run_stream(model.cast_params(params, jnp.bfloat16), cfg, x, capacity_frames=4,
                                  dtype=jnp.bfloat16))
    errs = {k: rel_err(np.stack([o[k] for o in outs]).astype(np.float32), np.stack([o[k] for o in ref]))
            for k in ["depth", "world_points", "pose_enc"]}
    assert all(e < 5e-2 for e in errs.values()), errs  # the README states the measured figures
    assert outs[0]["depth"].dtype == jnp.float32      # heads run in float32


def test_sharded_sweep_on_4_host_devices():
    code = """
import jax, numpy as np, jax.numpy as jnp
assert len(jax.devices()) == 4
from evict3r_jax import config, sweep
from evict3r_jax.budgets import Budget
import sys; sys.path.insert(0, 'tests')
from lively import lively_params
cfg = config.tiny(); params = lively_params(cfg, seed=11); N = 17
states = sweep.init_sweep(cfg, (42, 56), "evict3r", [Budget.tokens(b * N) for b in (2, 3, 4, 5)], layout="stacked")
mesh = sweep.sweep_mesh()
sharded = sweep.shard_sweep(states, mesh)
step_all = sweep.make_sweep_step(cfg, "evict3r")
plain = jax.tree_util.tree_map(jnp.array, states)
f = jnp.asarray(np.random.default_rng(0).random((3, 42, 56, 3), dtype=np.float32))
for t in range(2):
    o1, sharded = step_all(sweep.replicate(params, mesh), sharded, f[t])
    o2, plain = sweep.make_sweep_step(cfg, "evict3r")(params, plain, f[t])
assert len(sharded.kv.k.sharding.device_set) == 4
np.testing.assert_allclose(np.asarray(o1["depth"]), np.asarray(o2["depth"]), rtol=1e-5, atol=1e-5)
print("OK")
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-3000:]


# ------------------------------------------------------------------------------------------- properties
@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_layer_targets_hold_the_floor_and_never_exceed_the_budget(data):
    """targets_above_floor: each layer gets at least its floor and at most what it holds; the targets sum to the
    budget (less one token per layer of rounding) whenever the layers hold more than it, to all they hold
    otherwise."""
    layers_ = 4
    floor = np.array(data.draw(st.lists(st.integers(0, 50), min_size=layers_, max_size=layers_)))
    demand = floor + np.array(data.draw(st.lists(st.integers(0, 300), min_size=layers_, max_size=layers_)))
    budget = data.draw(st.integers(int(floor.sum()), int(demand.sum()) + 100))
    weights = np.array(data.draw(st.lists(st.floats(0.01, 1.0), min_size=layers_, max_size=layers_)))
    weights = (weights / weights.sum()).astype(np.float32)
    targets = np.asarray(eviction.targets_above_floor(jnp.asarray(floor, jnp.int32), jnp.asarray(demand, jnp.int32),
                                                      jnp.float32(budget), jnp.asarray(weights)))
    assert (targets >= floor).all() and (targets <= demand).all()
    assert targets.sum() <= budget
    if budget >= demand.sum():
        assert (targets == demand).all()          # a budget covering every token evicts nothing
    else:
        assert targets.sum() >= budget - layers_  # the whole budget is handed out, up to rounding


@pytest.mark.slow  # a compile per drawn shape
@settings(max_examples=8, deadline=None)
@given(policy=st.sampled_from(["evict3r", "uniform", "h2o", "window"]), budget_frames=st.integers(3, 6),
       headroom=st.sampled_from([1.0, 1.5, 2.0]), window=st.integers(0, 1), length=st.integers(4, 9))
def test_streams_keep_the_budget_frame_0_and_the_window(policy, budget_frames, headroom, window, length):
    cfg, params = tiny()
    state = stream.init_state(cfg, HW, policy=policy, budget=Budget.tokens(budget_frames * N), window=window,
                              headroom=headroom)
    step_fn = stream.make_step(cfg, policy=policy)
    for i, f in enumerate(frames(length)):
        out, state = step_fn(params, state, jnp.asarray(f))
        kept = np.asarray(out["stats"]["valid_tokens"])
        assert kept.sum() <= cfg.depth * budget_frames * N          # the total budget is a hard bound
        ids = retained(state)
        for l in range(cfg.depth):
            assert len(ids[l]) == len(set(ids[l]))                   # no token held twice
            assert set(range(N)) <= set(ids[l])                      # frame 0 never leaves
            if window and policy in ("evict3r", "uniform"):
                assert set(range(i * N, (i + 1) * N)) <= set(ids[l])  # the protected window stays
