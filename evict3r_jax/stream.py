"""Streaming inference: one jitted ``step(params, state, frame) -> (outputs, state)`` per frame.

    state = init_state(cfg, (H, W), capacity_frames=64)
    step_fn = make_step(cfg)                       # compiled once for the whole stream
    for frame in frames:                           # [H, W, 3] in [0, 1]
        out, state = step_fn(params, state, frame)

The frame index lives in the state as a traced int32, and the state is donated, so the step compiles once and
updates the caches in place.
"""

from __future__ import annotations

import functools
from typing import Iterable, Iterator

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from evict3r_jax import aggregator, cache, model
from evict3r_jax.config import ModelConfig
from evict3r_jax.heads import camera

init_state = cache.init_state


def step(params: dict, state: cache.StreamState, frame: Float[Array, "h w 3"], *, cfg: ModelConfig,
         camera_mode: str = "upstream") -> tuple[dict, cache.StreamState]:
    """One frame through the aggregator (over the KV cache) and the heads.

    Outputs: depth [h, w], depth_conf [h, w], world_points [h, w, 3], world_points_conf [h, w], pose_enc [9],
    extrinsic [3, 4], intrinsic [3, 3]; and ``stats``: per-layer valid tokens, cache overflow, camera drops.
    """
    h, w, _ = frame.shape
    t = state.step
    p_agg = params["aggregator"]
    tokens = aggregator.embed_frames(p_agg, cfg, frame[None].astype(state.kv.k.dtype), (t == 0)[None])
    free_before = (~state.kv.valid).sum(-1)
    collect = cfg.collected_layers
    layer_out, kv = aggregator.run_blocks(p_agg, cfg, tokens[None], aggregator.token_positions(cfg, h, w),
                                          cache.global_attention_over_cache(t), state.kv, collect)
    cam, slots, dropped = cache.claim_camera_slots(state.camera, cfg.camera_iterations)
    last = layer_out[collect.index(cfg.depth - 1)].astype(jnp.float32)          # [b=1, s=1, p, 2d]
    encs, cam = camera.camera_head(params["camera_head"], cfg, last,
                                   cache.camera_attention_over_cache(slots, t, camera_mode), cam)
    dense = model.dense_heads(params, cfg, layer_out[:, 0], collect, (h, w))
    outputs = {k: v[0] for k, v in dense.items()}
    outputs.update(model.camera_outputs(encs[-1, 0, 0], (h, w)))
    outputs["stats"] = dict(
        frame_index=t,
        valid_tokens=kv.valid.sum(-1),
        overflow=free_before < tokens.shape[1],  # [L] True where the frame did not fit
        camera_valid_tokens=cam.valid.sum(),
        camera_dropped_frame=dropped,
    )
    return outputs, cache.StreamState(kv=kv, camera=cam, step=t + 1)


def make_step(cfg: ModelConfig, camera_mode: str = "upstream"):
    """The jitted step for a config, with the state donated (updated in place)."""
    return jax.jit(functools.partial(step, cfg=cfg, camera_mode=camera_mode), donate_argnums=(1,))


def run_stream(params: dict, cfg: ModelConfig, frames: Iterable[Array], capacity_frames: int,
               camera_mode: str = "upstream") -> Iterator[dict]:
    """Stream frames (each [h, w, 3]) through ``step`` and yield per-frame outputs as numpy-backed arrays.

    Raises ``ValueError`` before the frame that would overflow the cache (no eviction here), or on a frame
    whose size differs from the first one's.
    """
    state, step_fn, size = None, make_step(cfg, camera_mode), None
    for i, frame in enumerate(frames):
        frame = jnp.asarray(frame, jnp.float32)
        if size is None:
            size = frame.shape
            state = init_state(cfg, frame.shape[:2], capacity_frames)
        elif frame.shape != size:
            raise ValueError(f"frame {i} has shape {frame.shape}, but the stream started with {size}")
        if i >= capacity_frames:
            raise ValueError(f"frame {i}: the KV cache holds {capacity_frames} frames and nothing is evicted")
        out, state = step_fn(params, state, frame)
        yield out
