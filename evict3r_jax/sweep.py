"""Many budgets, policies or streams in one compiled program, optionally sharded over devices.

    states = init_sweep(cfg, (H, W), "evict3r", [Budget.tokens(b) for b in (200, 400, 800)])
    step_all = make_sweep_step(cfg, "evict3r")
    for frame in frames:
        outs, states = step_all(params, states, frame)  # outs[key] has a leading budget axis

A sweep's states come in one of two layouts, chosen by ``init_sweep`` and recognised by the step at trace time:

- ``"stacked"``: one state whose leaves have a leading member axis, stepped by ``jax.vmap(stream.step)``. Every
  member has the capacity of the largest plan (so they stack); budgets, temperatures and horizons are traced
  leaves. The layout for GPUs and TPUs, where the members' work runs side by side, and the one ``shard_sweep``
  spreads over devices.
- ``"members"``: a tuple of ordinary states, each with its own plan's capacity, stepped one after another inside
  the same compiled program. On a CPU the members cannot run side by side anyway (each step already uses every
  core), and vmap only adds work there: the smaller budgets carry the largest one's capacity (P=0.1 at 14336
  slots cost 1.15x its own 4096), the cache's layers are copied out per member, and the vmapped DPT convolutions
  ran 1.5x slower than four unbatched ones. The price is compile time: one traced step per member (mid preset,
  four budgets: 9.7 s against 5.3 s for one stream).

``"auto"`` (the default) is members on the CPU and stacked elsewhere. In both layouts the frame's patch embedding
(DINOv2), which depends on the image alone, is computed once for every member.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from evict3r_jax import aggregator, stream
from evict3r_jax.budgets import Budget, plan_cache
from evict3r_jax.config import ModelConfig
from evict3r_jax.eviction import get_policy

LAYOUTS = ("auto", "stacked", "members")


def resolve_layout(layout: str = "auto") -> str:
    """``"auto"``: ``"members"`` on the CPU backend, ``"stacked"`` on GPUs and TPUs."""
    if layout not in LAYOUTS:
        raise ValueError(f"sweep layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "auto":
        return "members" if jax.default_backend() == "cpu" else "stacked"
    return layout


def stack(states):
    return jax.tree_util.tree_map(lambda *xs: jax.numpy.stack(xs), *states)


def is_members(states) -> bool:
    """Whether ``states`` is a sweep in the members layout (a tuple of states) rather than stacked."""
    return isinstance(states, tuple)


def size(states) -> int:
    """How many members a sweep has, in either layout."""
    return len(states) if is_members(states) else int(states.step.shape[0])


def unstack(tree, i):
    """Member ``i`` of a sweep (its state, or its slice of stacked outputs)."""
    return tree[i] if is_members(tree) else jax.tree_util.tree_map(lambda x: x[i], tree)


def capacities(states) -> list[int]:
    """Each member's cache capacity in token slots per layer."""
    return [int(unstack(states, i).kv.valid.shape[-1]) for i in range(size(states))]


def init_sweep(cfg: ModelConfig, image_hw: tuple[int, int], policy: str, budgets: Sequence[Budget], *,
               temps: Sequence[float] | None = None, headroom: float = 1.5, layout: str = "auto", **options):
    """One state per budget (and temperature), in ``layout`` (see the module docstring): stacked at the largest
    plan's capacity, or a tuple of states at their own plans' capacities."""
    temps = list(temps) if temps is not None else [options.pop("temp", 1.5)] * len(budgets)
    if len(temps) != len(budgets):
        raise ValueError("give one temperature per budget")
    if not budgets:
        raise ValueError("a sweep needs at least one budget")
    if resolve_layout(layout) == "members":
        return tuple(stream.init_state(cfg, image_hw, policy=policy, budget=b, temp=t, headroom=headroom, **options)
                     for b, t in zip(budgets, temps))
    cum_dtype = get_policy(policy).cum_dtype
    dtype = options.get("dtype", jax.numpy.float32)
    capacity = max(plan_cache(cfg, image_hw, b, headroom=headroom, dtype=dtype, cum_dtype=cum_dtype).capacity
                   for b in budgets)
    return stack([stream.init_state(cfg, image_hw, policy=policy, budget=b, temp=t, headroom=headroom,
                                    capacity_tokens=capacity, **options) for b, t in zip(budgets, temps)])


def _advance(cfg: ModelConfig, policy: str, camera_mode: str, independent_frames: bool):
    """(params, states, frame or frames, patches or None) -> (outputs with a leading member axis, states), for
    either layout; ``patches`` are the shared frame's ``aggregator.patch_tokens`` (None with independent frames)."""
    fn = functools.partial(stream.step, cfg=cfg, policy=policy, camera_mode=camera_mode)
    vmapped = jax.vmap(lambda params, state, frame, patches: fn(params, state, frame, patches=patches),
                       in_axes=(None, 0, 0 if independent_frames else None, None))

    def advance(params, states, frame, patches):
        if not is_members(states):
            return vmapped(params, states, frame, patches)
        results = [fn(params, state, frame[i] if independent_frames else frame, patches=patches)
                   for i, state in enumerate(states)]
        outputs = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[r[0] for r in results])
        return outputs, tuple(r[1] for r in results)

    return advance


def _shared_patches(params, cfg: ModelConfig, frame):
    return aggregator.patch_tokens(params["aggregator"], cfg, frame[None])


def make_sweep_step(cfg: ModelConfig, policy: str, *, camera_mode: str = "upstream", independent_frames=False):
    """The jitted step of a sweep in either layout: one frame shared by every member, or (``independent_frames``)
    one frame per member, [K, h, w, 3]. The states are donated."""
    advance = _advance(cfg, policy, camera_mode, independent_frames)

    def step_all(params, states, frame):
        patches = None if independent_frames else _shared_patches(params, cfg, frame)
        return advance(params, states, frame, patches)

    return jax.jit(step_all, donate_argnums=(1,))


def make_multi_policy_step(cfg: ModelConfig, policies: Sequence[str], *, camera_mode: str = "upstream"):
    """One compiled program stepping a sweep of every policy: {policy: states in either layout} -> (outputs,
    states); the frame's patch embedding is computed once for all of them."""
    advances = {p: _advance(cfg, p, camera_mode, False) for p in policies}

    def step_all(params, states, frame):
        patches = _shared_patches(params, cfg, frame)  # the cache dtype does not change the patch tokens
        results = {p: advances[p](params, states[p], frame, patches) for p in policies}
        return {p: r[0] for p, r in results.items()}, {p: r[1] for p, r in results.items()}

    return jax.jit(step_all, donate_argnums=(1,))


def sweep_mesh(devices=None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("sweep",))


def shard_sweep(states, mesh: Mesh):
    """Place the leading (budget or stream) axis of a stacked sweep across the mesh's devices; the step then runs
    in parallel."""
    if is_members(states):
        raise ValueError("sharding a sweep over devices needs the stacked layout: init_sweep(..., layout='stacked')")
    sharding = NamedSharding(mesh, PartitionSpec("sweep"))
    return jax.device_put(states, sharding)


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))

