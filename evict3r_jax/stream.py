"""Streaming inference: one jitted ``step(params, state, frame) -> (outputs, state)`` per frame.

    state = init_state(cfg, (H, W), policy="evict3r", budget=Budget.tokens(2000))
    step_fn = make_step(cfg, policy="evict3r")     # compiled once for the whole stream
    for frame in frames:                           # [H, W, 3] in [0, 1]
        out, state = step_fn(params, state, frame)

The frame index lives in the state as a traced int32 and the state is donated, so the step compiles once and
updates the caches in place. Eviction runs after the heads, as upstream: a frame's own outputs use the cache
before its eviction. Budgets, temperatures and horizons are traced too: ``jax.vmap`` of the step over states
sweeps budgets (``sweep.py``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from evict3r_jax import aggregator, cache, eviction, hardware, model
from evict3r_jax.budgets import Budget, plan_cache
from evict3r_jax.config import ModelConfig
from evict3r_jax.heads import camera

DEFAULT_KEY_BLOCK = 1024


def init_state(cfg: ModelConfig, image_hw: tuple[int, int], capacity_frames: int | None = None, *,
               policy: str = "none", budget: Budget | None = None, headroom: float = 1.5, temp: float = 1.5,
               window: int = 0, horizon_frames: int | None = None, camera_capacity_frames: int | None = None,
               seed: int = 0, dtype=jnp.float32, key_block: int = DEFAULT_KEY_BLOCK,
               capacity_tokens: int | None = None) -> cache.StreamState:
    """An empty stream state for ``policy``.

    Capacity: ``capacity_frames`` frames of tokens per layer (or ``capacity_tokens``), or, with a ``budget``, the planned capacity
    (``budgets.plan_cache``: headroom over the average per-layer budget plus one frame). ``policy="none"``
    never evicts: the capacity bounds the stream (the step reports ``overflow``).
    ``evict3r_official`` needs the declared length T (``horizon_frames`` or a fractional budget's).
    Raises ValueError for a budget below the hard-protected tokens (frame 0 and the ``window`` recent frames).
    """
    pol = eviction.get_policy(policy)
    n = cfg.tokens_per_frame(*image_hw)
    if budget is None and policy != "none":
        raise ValueError(f"policy {policy!r} needs a budget")
    if budget is not None:
        plan = plan_cache(cfg, image_hw, budget, headroom=headroom, dtype=dtype, cum_dtype=pol.cum_dtype,
                          key_block=key_block)
        capacity, per_layer = plan.capacity, plan.budget_per_layer
    elif capacity_frames is None:
        raise ValueError("give capacity_frames or a budget")
    else:
        capacity, per_layer = capacity_frames * n, float(capacity_frames * n)
    if capacity_frames is not None:
        capacity = capacity_frames * n
    if capacity_tokens is not None:  # an explicit capacity (a sweep's shared one)
        capacity = capacity_tokens
    if capacity > key_block and capacity % key_block:
        capacity = -(-capacity // key_block) * key_block  # blocked attention needs whole key blocks
    if budget is not None and budget.kind == "fraction":
        horizon_frames = budget.horizon_frames if horizon_frames is None else horizon_frames
        # The official code forms T * L * N * P in double precision and applies it in float32.
        budget_total = float(budget.horizon_frames * cfg.depth * n) * budget.value
    else:
        budget_total = cfg.depth * per_layer
    if policy.startswith("evict3r_official") and horizon_frames is None:
        raise ValueError(f"{policy} needs the declared sequence length (horizon_frames)")
    protected = n * (1 + window)
    if policy in ("evict3r", "uniform", "h2o", "random", "window") and per_layer < protected:
        raise ValueError(f"budget of {per_layer:.0f} tokens per layer is below the {protected} hard-protected tokens "
                         f"(frame 0 and {window} recent frames of {n} tokens); raise the budget or lower window")
    if policy != "none" and capacity < per_layer + n:
        raise ValueError(f"capacity {capacity} tokens per layer cannot hold the budget {per_layer:.0f} plus a frame")
    # The camera cache defaults to the declared length when there is one (upstream never prunes it).
    cam_frames = camera_capacity_frames or max(horizon_frames or capacity // n, 2)
    kv, cam = cache.init_caches(cfg, image_hw, capacity, cam_frames, dtype)
    ev = eviction.EvictionState(
        cum=jnp.zeros(kv.valid.shape, pol.cum_dtype), exposure=jnp.zeros(kv.valid.shape, jnp.int32),
        budget_total=jnp.float32(budget_total), temp=jnp.float32(temp),
        horizon=jnp.int32(-1 if horizon_frames is None else horizon_frames), window=jnp.int32(window),
        key=jax.random.PRNGKey(seed))
    return cache.StreamState(kv=kv, camera=cam, eviction=ev, step=jnp.zeros((), jnp.int32))


def apply_eviction(policy: eviction.Policy, state_kv: cache.KVCache, ev: eviction.EvictionState, stats, t, n: int,
                   num_special: int):
    """Policy update + allocation + eviction after the step. Returns (kv, ev, per-layer eviction stats)."""
    ctx = eviction.StepContext(frame_index=t, tokens_per_frame=n, num_special=num_special, valid=state_kv.valid,
                               frame_id=state_kv.frame_id, token_id=state_kv.token_id)
    ev, rank_class, priority = policy.update(ev, stats, ctx)
    wanted = policy.allocate(ev, stats, ctx)
    capacity = state_kv.valid.shape[1]
    count = ctx.key_count
    limit = capacity - n  # the next frame needs n free slots
    target = jnp.minimum(wanted, limit)
    order = state_kv.frame_id * n + state_kv.token_id
    valid = eviction.evict(state_kv.valid, order, rank_class, priority, target)
    kept = valid.sum(-1)
    report = dict(evicted=count - kept, target=jnp.minimum(wanted, eviction.NO_LIMIT),
                  clipped=jnp.maximum(jnp.minimum(wanted, count) - limit, 0))
    if policy.needs_stats:
        # Evict3R's per-layer sparsity signal (what softmax(-var / temp) allocates by), for plots.
        report["attention_weights"] = eviction.layer_weights(stats, state_kv.valid, ev.temp)
    return dataclasses.replace(state_kv, valid=valid), ev, report


def step(params: dict, state: cache.StreamState, frame: Float[Array, "h w 3"], *, cfg: ModelConfig,
         policy: str = "none", camera_mode: str = "upstream", key_block: int = DEFAULT_KEY_BLOCK,
         collect: tuple[int, ...] | None = None, attention: str = "auto",
         patches: Float[Array, "1 q d"] | None = None) -> tuple[dict, cache.StreamState]:
    """One frame through the aggregator (over the KV cache), the heads, then the eviction policy.

    Outputs: depth [h, w], depth_conf [h, w], world_points [h, w, 3], world_points_conf [h, w], pose_enc [9],
    extrinsic [3, 4], intrinsic [3, 3]; and ``stats``: per-layer valid tokens before/after eviction, evicted,
    target and clipped tokens, overflow (a frame that did not fit: policy "none" past its capacity), and the
    camera cache's occupancy and dropped frame. With ``collect`` (layer indices, a superset of what the heads
    read), ``layers`` [len(collect), p, 2*embed] carries those aggregator outputs, for parity checks.
    ``attention`` picks the cache attention (``cache.cache_attention_fn``: the Pallas kernel on GPU/TPU), for
    the platform being built for (``hardware.building_for``; ``make_step``'s ``platform``).
    ``patches``: the frame's ``aggregator.patch_tokens`` where the caller computed them already (a sweep does
    once for all its members); else they are computed here.
    """
    pol = eviction.get_policy(policy)
    if state.eviction.cum.dtype != jnp.dtype(pol.cum_dtype):
        raise ValueError(f"state was made for another policy (scores {state.eviction.cum.dtype}, {policy} "
                         f"uses {jnp.dtype(pol.cum_dtype)})")
    h, w, _ = frame.shape
    t = state.step
    p_agg = params["aggregator"]
    if patches is None:
        patches = aggregator.patch_tokens(p_agg, cfg, frame[None])
    tokens = aggregator.with_special_tokens(p_agg, patches, (t == 0)[None])
    n = tokens.shape[1]
    free_before = (~state.kv.valid).sum(-1)
    debug_layers = collect is not None
    collect = cfg.collected_layers if collect is None else tuple(collect)
    if not set(cfg.collected_layers) <= set(collect):
        raise ValueError(f"collect={collect} must include the layers the heads read: {cfg.collected_layers}")
    stats0 = jnp.zeros(state.kv.valid.shape, jnp.float32)
    layer_out, (kv, key_stats) = aggregator.run_blocks(
        p_agg, cfg, tokens[None], aggregator.token_positions(cfg, h, w),
        cache.global_attention_over_cache(t, key_block, pol.needs_stats, attention), (state.kv, stats0),
        collect)
    cam, slots, dropped = cache.claim_camera_slots(state.camera, cfg.camera_iterations)
    last = layer_out[collect.index(cfg.depth - 1)].astype(jnp.float32)          # [b=1, s=1, p, 2d]
    encs, cam = camera.camera_head(params["camera_head"], cfg, last,
                                   cache.camera_attention_over_cache(slots, t, camera_mode), cam)
    dense = model.dense_heads(params, cfg, layer_out[:, 0], collect, (h, w))
    outputs = {k: v[0] for k, v in dense.items()}
    outputs.update(model.camera_outputs(encs[-1, 0, 0], (h, w)))
    if debug_layers:
        outputs["layers"] = layer_out[:, 0, 0]
    valid_before = kv.valid.sum(-1)
    ev = state.eviction
    report = {}
    if policy != "none":
        kv, ev, report = apply_eviction(pol, kv, ev, key_stats, t, n, cfg.num_special_tokens)
    outputs["stats"] = dict(
        frame_index=t,
        valid_before_eviction=valid_before,
        valid_tokens=kv.valid.sum(-1),
        overflow=free_before < n,  # [L] True where the frame did not fit
        camera_valid_tokens=cam.valid.sum(),
        camera_dropped_frame=dropped,
        **report,
    )
    return outputs, cache.StreamState(kv=kv, camera=cam, eviction=ev, step=t + 1)


def make_step(cfg: ModelConfig, *, policy: str = "none", camera_mode: str = "upstream",
              key_block: int = DEFAULT_KEY_BLOCK, collect: tuple[int, ...] | None = None, attention: str = "auto",
              platform: str | None = None):
    """The jitted step for a config and policy, with the state donated (updated in place).

    ``platform`` ("cpu", "cuda", "rocm" or "tpu"; None: the host's) is what every kernel is chosen for, whatever
    the host: a step made for "cuda" here lowers to the Triton and cuDNN calls a GPU would compile
    (``step_fn.trace(params, state, frame).lower(lowering_platforms=("cuda",))``). With ``attention="auto"`` on
    the host's own platform, a kernel that fails its self-check (``doctor.failed_kernels``) is replaced by its
    XLA form, with one warning naming the reason. The call that compiles is followed by
    ``hardware.release_free_heap``, so a caller of the step keeps the tool's memory bound.
    """
    platform = hardware.check_platform(platform or hardware.host_platform())
    disabled = frozenset()
    if attention == "auto" and platform == hardware.host_platform():
        from evict3r_jax import doctor

        disabled = doctor.failed_kernels()
    fn = functools.partial(step, cfg=cfg, policy=policy, camera_mode=camera_mode, key_block=key_block,
                           collect=collect, attention=attention)

    def built_for_platform(params, state, frame):
        with hardware.building_for(platform, disabled):
            return fn(params, state, frame)

    return ReleasingStep(jax.jit(built_for_platform, donate_argnums=(1,)))


class ReleasingStep:
    """A jitted step that gives the compiler's freed heap back to the OS after each call that compiled
    (``hardware.release_free_heap``: the compile, not the stream, is otherwise the process's peak). Everything
    else (``lower``, ``trace``, ``_cache_size``) is the jitted function's."""

    def __init__(self, jitted):
        self._jitted = jitted
        self._compiled = 0

    def __call__(self, *args):
        result = self._jitted(*args)
        compiled = self._jitted._cache_size()
        if compiled != self._compiled:
            self._compiled = compiled
            jax.block_until_ready(result)
            hardware.release_free_heap()
        return result

    def __getattr__(self, name):
        return getattr(self._jitted, name)


def run_stream(params: dict, cfg: ModelConfig, frames: Iterable[Array], capacity_frames: int | None = None,
               camera_mode: str = "upstream", policy: str = "none", **state_options) -> Iterator[dict]:
    """Stream frames (each [h, w, 3]) through ``step`` and yield per-frame outputs.

    Raises ``ValueError`` on a frame whose size differs from the first one's, and, for ``policy="none"``,
    before the frame that would overflow the cache.
    """
    state, step_fn, size = None, make_step(cfg, policy=policy, camera_mode=camera_mode), None
    for i, frame in enumerate(frames):
        frame = jnp.asarray(frame, jnp.float32)
        if size is None:
            size = frame.shape
            state = init_state(cfg, frame.shape[:2], capacity_frames, policy=policy, **state_options)
        elif frame.shape != size:
            raise ValueError(f"frame {i} has shape {frame.shape}, but the stream started with {size}")
        if policy == "none" and (i + 1) * cfg.tokens_per_frame(*size[:2]) > state.kv.valid.shape[1]:
            raise ValueError(f"frame {i}: the KV cache holds {state.kv.valid.shape[1]} tokens per layer and "
                             f"policy 'none' evicts nothing")
        out, state = step_fn(params, state, frame)  # the compiling call releases the compiler's heap itself
        yield out
