"""Eviction policies for the static-shape KV cache (Evict3R, its official variant, and baselines).

After each streaming step, a policy (1) updates per-slot scores from the step's per-key attention statistic
``A[l, slot]`` (head-mean, query-summed softmax probability) and (2) splits the total budget across layers;
then ``evict`` clears ``valid`` on the lowest-priority slots of every layer that is over its target. Nothing
here has a data-dependent shape: budgets, temperatures, horizons and frame indices are traced, so one compiled
step serves every budget (and ``jax.vmap`` sweeps them).

A policy is the pair (``update``, ``allocate``); ``evict`` and the cache code are shared by all of them:

  update(ev, stat, ctx)   -> (ev, rank_class [L, C] int, priority [L, C] f32)
  allocate(ev, stat, ctx) -> target [L] int: tokens each layer may keep after this step

Slots are ranked by (rank_class, priority, age): class 2 is hard-protected (never evicted while the budget
allows, which set-up guarantees for ``evict3r``), class 1 soft-protected (specials: evicted only when nothing
else is left), class 0 ordinary. Ties in priority evict the older token first.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from evict3r_jax import hardware
from evict3r_jax.kernels import cpu_select
from evict3r_jax.trees import pytree_dataclass

NO_LIMIT = jnp.iinfo(jnp.int32).max // 2



@pytree_dataclass
class EvictionState:
    """Per-slot scores and the traced policy settings of one stream.

    ``cum`` is float16 for ``evict3r_official`` (the official code's dtype, fp16 adds included) and float32
    otherwise. ``budget_total`` is the budget summed over layers, in tokens.
    """

    cum: Float[Array, "L C"]
    exposure: Int[Array, "L C"]
    budget_total: Float[Array, ""]
    temp: Float[Array, ""]
    horizon: Int[Array, ""]       # declared sequence length T (evict3r_official); -1 when not used
    window: Int[Array, ""]        # recent frames hard-protected (besides frame 0)
    key: Array                    # PRNG key (random policies)


class StepContext(NamedTuple):
    """What a policy may read about the step that just ran (all traced)."""

    frame_index: Int[Array, ""]
    tokens_per_frame: int          # N, static
    num_special: int               # camera + register tokens per frame, static
    valid: Bool[Array, "L C"]      # after this frame's tokens were written
    frame_id: Int[Array, "L C"]
    token_id: Int[Array, "L C"]

    @property
    def is_new(self):
        return self.valid & (self.frame_id == self.frame_index)

    @property
    def is_special(self):
        return self.valid & (self.token_id < self.num_special)

    @property
    def key_count(self):
        return self.valid.sum(-1)


class Policy(NamedTuple):
    name: str
    needs_stats: bool
    cum_dtype: object
    update: Callable
    allocate: Callable


# ----------------------------------------------------------------------------------------------- shared pieces
def layer_weights(stat: Float[Array, "L C"], valid: Bool[Array, "L C"], temp) -> Float[Array, "L"]:
    """Evict3R's allocation: softmax(-var / temp) of each layer's population variance of the statistic."""
    count = valid.sum(-1).astype(jnp.float32)
    mean = jnp.where(valid, stat, 0.0).sum(-1) / count
    var = jnp.where(valid, jnp.square(stat - mean[:, None]), 0.0).sum(-1) / count
    return jax.nn.softmax(-var / temp)


def hard_protected(ctx: StepContext, window) -> Bool[Array, "L C"]:
    """Frame 0 and the ``window`` most recent frames (the current one included)."""
    recent = (window > 0) & (ctx.frame_id > ctx.frame_index - window)
    return ctx.valid & ((ctx.frame_id == 0) | recent)


def targets_above_floor(floor: Int[Array, "L"], demand: Int[Array, "L"], budget_total,
                        weights: Float[Array, "L"]) -> Int[Array, "L"]:
    """floor + a weighted water-filling of the spare budget, capped by each layer's demand (its valid tokens).

    Budget a layer cannot use flows to the others in proportion to their weights, so the targets never sum
    above the budget, and a budget covering every token evicts nothing.
    """
    need = jnp.maximum(demand - floor, 0).astype(jnp.float32)
    spare = jnp.maximum(budget_total - floor.sum(), 0.0)

    def fill(_, carry):
        alloc, left = carry
        open_ = alloc < need
        w = jnp.where(open_, weights, 0.0)
        share = jnp.where(w.sum() > 0, left * w / jnp.maximum(w.sum(), 1e-30), 0.0)
        give = jnp.minimum(share, need - alloc)
        return alloc + give, left - give.sum()

    alloc, _ = jax.lax.fori_loop(0, floor.shape[0], fill, (jnp.zeros_like(need), spare))
    covered = spare >= need.sum()  # a budget covering every token evicts nothing, float32 round-off or not
    return floor + jnp.where(covered, need, jnp.floor(alloc + 1e-4)).astype(jnp.int32)


def exposure_update(ev: EvictionState, ctx: StepContext) -> Int[Array, "L C"]:
    return jnp.where(ctx.is_new, 1, ev.exposure + 1)


def evict(valid: Bool[Array, "L C"], order: Int[Array, "L C"], rank_class: Int[Array, "L C"],
          priority: Float[Array, "L C"], target: Int[Array, "L"]) -> Bool[Array, "L C"]:
    """Keep each layer's ``target`` best valid slots by (class, priority, newer first); clear the rest.

    On the CPU with the kernels' library built, a selection in C++ (``kernels.cpu_select``) finds the same set
    as the sort (``sorted_keep``, used on other platforms): 1.8 instead of 37 ms at 8 layers x 17k slots. The
    library is only consulted (and built) when the step is built for the CPU (``hardware.target_platform``)."""
    args = (valid, order, rank_class, priority, target)
    if (hardware.target_platform() == "cpu" and hardware.kernel_enabled("cpu")
            and cpu_select.available()):
        return jax.lax.platform_dependent(*args, cpu=cpu_select.keep, default=sorted_keep)
    return sorted_keep(*args)


def sorted_keep(valid: Bool[Array, "L C"], order: Int[Array, "L C"], rank_class: Int[Array, "L C"],
                priority: Float[Array, "L C"], target: Int[Array, "L"]) -> Bool[Array, "L C"]:
    """``evict`` by one sort per layer: the reference, and the form for GPUs and TPUs."""

    def one_layer(valid, order, cls, pri, tgt):
        # Sort descending by goodness: invalid slots last. Sort keys ascend, so negate.
        cls_key = jnp.where(valid, -cls, 1)
        pri_key = jnp.where(valid, -pri, jnp.inf)
        _, _, _, idx = jax.lax.sort((cls_key, pri_key, -order, jnp.arange(valid.shape[0])), num_keys=3)
        rank = jnp.zeros_like(idx).at[idx].set(jnp.arange(idx.shape[0]))
        return valid & (rank < tgt)

    return jax.vmap(one_layer)(valid, order, rank_class, priority, target)


# ----------------------------------------------------------------------------------------------- policies
def _none_update(ev, stat, ctx):
    zeros = jnp.zeros(ctx.valid.shape, jnp.int32)
    return ev, zeros, zeros.astype(jnp.float32)


def _none_allocate(ev, stat, ctx):
    return jnp.full(ctx.valid.shape[:1], NO_LIMIT, jnp.int32)


def _official_active(ev, ctx):
    return (ctx.frame_index >= 1) & (ctx.frame_index <= ev.horizon - 2)


def _official_update(ev, stat, ctx):
    """The official procedure's scores (spec D.2): fp16 cumulative sum of A * K with fp16 adds."""
    inf16 = jnp.float16(jnp.inf)
    scaled = (stat * ctx.key_count[:, None].astype(jnp.float32)).astype(jnp.float16)
    accumulated = (scaled.astype(jnp.float32) + ev.cum.astype(jnp.float32)).astype(jnp.float16)
    cum = jnp.where(ctx.is_new, scaled, accumulated)
    cum = jnp.where(ctx.is_new & ctx.is_special, inf16, cum)
    exposure = exposure_update(ev, ctx)
    first = ctx.frame_index == 0
    cum = jnp.where(first, jnp.where(ctx.is_new, inf16, ev.cum), jnp.where(_official_active(ev, ctx), cum, ev.cum))
    exposure = jnp.where(first, jnp.where(ctx.is_new, 1, ev.exposure),
                         jnp.where(_official_active(ev, ctx), exposure, ev.exposure))
    ev = dataclasses.replace(ev, cum=cum, exposure=exposure)
    # score = cum / (exposure + 1e-6) in float32; +inf "protection" is only a score, as in the code.
    priority = ev.cum.astype(jnp.float32) / (ev.exposure.astype(jnp.float32) + 1e-6)
    return ev, jnp.zeros(ctx.valid.shape, jnp.int32), priority


def _official_allocate(ev, stat, ctx):
    """tk_rm = int32(N (i+1) - B * alpha) in float32 (truncation toward zero); keep N (i+1) - tk_rm."""
    full = jnp.float32(ctx.tokens_per_frame) * (ctx.frame_index + 1).astype(jnp.float32)
    tk_rm = (full - ev.budget_total * layer_weights(stat, ctx.valid, ev.temp)).astype(jnp.int32)
    target = ctx.tokens_per_frame * (ctx.frame_index + 1) - tk_rm
    return jnp.where(_official_active(ev, ctx), target, NO_LIMIT)


def _official_random_update(ev, stat, ctx):
    """The code's unused rand_rm flag: random victims, sparing cache positions 0-4 (frame 0's specials)."""
    ev, _, _ = _official_update(ev, stat, ctx)
    key, sub = jax.random.split(ev.key)
    spared = ctx.valid & (ctx.frame_id == 0) & (ctx.token_id < ctx.num_special)
    return (dataclasses.replace(ev, key=key), jnp.where(spared, 2, 0),
            jax.random.uniform(sub, ctx.valid.shape))


def _cumulative_update(scale_by_key_count: bool):
    def update(ev, stat, ctx):
        contribution = stat * (ctx.key_count[:, None].astype(jnp.float32) if scale_by_key_count else 1.0)
        cum = jnp.where(ctx.is_new, contribution, ev.cum + contribution)
        ev = dataclasses.replace(ev, cum=cum, exposure=exposure_update(ev, ctx))
        hard = hard_protected(ctx, ev.window)
        cls = jnp.where(hard, 2, jnp.where(ctx.is_special, 1, 0))
        priority = ev.cum / (ev.exposure + 1e-6) if scale_by_key_count else ev.cum
        return ev, cls, priority

    return update


def _protection_classes(ev, ctx):
    return jnp.where(hard_protected(ctx, ev.window), 2, jnp.where(ctx.is_special, 1, 0))


def _random_update(ev, stat, ctx):
    key, sub = jax.random.split(ev.key)
    ev = dataclasses.replace(ev, key=key)
    return ev, _protection_classes(ev, ctx), jax.random.uniform(sub, ctx.valid.shape)


def _window_update(ev, stat, ctx):
    # Newer frames rank higher; frame 0 is hard-protected: an anchor plus a sliding window of recent frames.
    cls = jnp.where(hard_protected(ctx, ev.window), 2, 0)
    return ev, cls, ctx.frame_id.astype(jnp.float32)


def _weighted_allocate(ev, stat, ctx):
    floor = hard_protected(ctx, ev.window).sum(-1).astype(jnp.int32)
    return targets_above_floor(floor, ctx.key_count, ev.budget_total, layer_weights(stat, ctx.valid, ev.temp))


def _uniform_allocate(ev, stat, ctx):
    floor = hard_protected(ctx, ev.window).sum(-1).astype(jnp.int32)
    L = ctx.valid.shape[0]
    return targets_above_floor(floor, ctx.key_count, ev.budget_total, jnp.full((L,), 1.0 / L))


POLICIES: dict[str, Policy] = {
    "none": Policy("none", False, jnp.float32, _none_update, _none_allocate),
    "evict3r": Policy("evict3r", True, jnp.float32, _cumulative_update(True), _weighted_allocate),
    "evict3r_official": Policy("evict3r_official", True, jnp.float16, _official_update, _official_allocate),
    "evict3r_official_random": Policy("evict3r_official_random", True, jnp.float16, _official_random_update,
                                      _official_allocate),
    "uniform": Policy("uniform", True, jnp.float32, _cumulative_update(True), _uniform_allocate),
    "h2o": Policy("h2o", True, jnp.float32, _cumulative_update(False), _uniform_allocate),
    "random": Policy("random", False, jnp.float32, _random_update, _uniform_allocate),
    "window": Policy("window", False, jnp.float32, _window_update, _uniform_allocate),
}


def get_policy(name: str) -> Policy:
    try:
        return POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown eviction policy {name!r}; choose one of {sorted(POLICIES)}") from None
