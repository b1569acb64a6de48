"""Many budgets, policies or streams in one compiled program, optionally sharded over devices.

    states = init_sweep(cfg, (H, W), "evict3r", [Budget.tokens(b) for b in (200, 400, 800)])
    step_all = make_sweep_step(cfg, "evict3r")          # vmap of stream.step over the leading axis
    for frame in frames:
        outs, states = step_all(params, states, frame)  # outs[key] has a leading budget axis

Every state of a sweep shares one static capacity (the largest budget's plan), so they stack; budgets,
temperatures and horizons are traced leaves of the state, so one compilation serves the whole sweep.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from evict3r_jax import stream
from evict3r_jax.budgets import Budget, plan_cache
from evict3r_jax.config import ModelConfig
from evict3r_jax.eviction import get_policy


def stack(states):
    return jax.tree_util.tree_map(lambda *xs: jax.numpy.stack(xs), *states)


def unstack(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def init_sweep(cfg: ModelConfig, image_hw: tuple[int, int], policy: str, budgets: Sequence[Budget], *,
               temps: Sequence[float] | None = None, headroom: float = 1.5, **options):
    """Stacked states, one per budget (and temperature), all with the capacity of the largest plan."""
    temps = list(temps) if temps is not None else [options.pop("temp", 1.5)] * len(budgets)
    if len(temps) != len(budgets):
        raise ValueError("give one temperature per budget")
    cum_dtype = get_policy(policy).cum_dtype
    dtype = options.get("dtype", jax.numpy.float32)
    capacity = max(plan_cache(cfg, image_hw, b, headroom=headroom, dtype=dtype, cum_dtype=cum_dtype).capacity
                   for b in budgets)
    return stack([stream.init_state(cfg, image_hw, policy=policy, budget=b, temp=t, headroom=headroom,
                                    capacity_tokens=capacity, **options) for b, t in zip(budgets, temps)])


def make_sweep_step(cfg: ModelConfig, policy: str, *, camera_mode: str = "upstream", independent_frames=False):
    """jit(vmap(step)) over the leading axis of the states; frames shared, or one per state."""
    fn = functools.partial(stream.step, cfg=cfg, policy=policy, camera_mode=camera_mode)
    vmapped = jax.vmap(fn, in_axes=(None, 0, 0 if independent_frames else None))
    return jax.jit(vmapped, donate_argnums=(1,))


def make_multi_policy_step(cfg: ModelConfig, policies: Sequence[str], *, camera_mode: str = "upstream"):
    """One compiled program stepping a sweep of every policy: {policy: stacked states} -> (outputs, states)."""
    steps = {p: jax.vmap(functools.partial(stream.step, cfg=cfg, policy=p, camera_mode=camera_mode),
                         in_axes=(None, 0, None)) for p in policies}

    def step_all(params, states, frame):
        results = {p: steps[p](params, states[p], frame) for p in policies}
        return {p: r[0] for p, r in results.items()}, {p: r[1] for p, r in results.items()}

    return jax.jit(step_all, donate_argnums=(1,))


def sweep_mesh(devices=None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("sweep",))


def shard_sweep(states, mesh: Mesh):
    """Place the leading (budget or stream) axis across the mesh's devices; the step then runs in parallel."""
    sharding = NamedSharding(mesh, PartitionSpec("sweep"))
    return jax.device_put(states, sharding)


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
