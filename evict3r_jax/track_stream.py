"""Streaming point tracking: a static-shape track state and a jitted step fed by the streaming model's layers.

    step = stream.make_step(cfg, collect=cfg.collected_layers)     # out["layers"]: what the track head reads
    track_step = track_stream.make_step(cfg, (H, W))               # mode="query" (default) or "upstream"
    tstate = track_stream.init_state(cfg, (H, W), num_slots=64)
    for t, frame in enumerate(frames):
        out, state = step(params, state, frame)
        points, add, drop = track_stream.queries(64, grid if t == 0 else None)
        tout, tstate = track_step(params, tstate, out["layers"], points, add, drop)   # track [64, 2], ...

Two modes:
  "upstream"  upstream ``inference()``: the tracker runs on the current frame alone (S = 1) with the previous
              frame's track as the query; upstream pins the query frame, so the track equals the query points on
              every frame, bit for bit, and only visibility and confidence change.
  "query"     each new frame is tracked against its slots' query frames: what the query frame gives the tracker
              (its pinned coordinates, sampled feature, correlation windows and position embedding) is kept per
              slot, so the refinement is upstream's two-frame call [query frame, current frame], initialised at
              the slot's last track (``init="last"``) or at the query (``init="query"``, upstream's clip init).

A fixed number of query slots with a validity mask: adding (``add``, from the current frame) or dropping
(``drop``) points changes arrays, never shapes, so the whole stream compiles once. Invalid slots are masked out of
the virtual tracks' attention, the only place tracks see each other.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from evict3r_jax.config import ModelConfig
from evict3r_jax.heads import track

MODES = ("query", "upstream")


def _fmap_hw(cfg: ModelConfig, image_hw: tuple[int, int]) -> tuple[int, int]:
    ps = cfg.patch_size
    return (image_hw[0] // ps * ps // track.DOWN_RATIO, image_hw[1] // ps * ps // track.DOWN_RATIO)


def init_state(cfg: ModelConfig, image_hw: tuple[int, int], num_slots: int) -> dict:
    """An empty track state (no valid slot). Fields, Q = num_slots, C = track features:

    valid [Q] bool; query [Q, 2] pixels (mode "upstream": the fed-back track); last [Q, 2] the latest track;
    query_frame [Q] int32; feat [Q, C], windows [Q, levels * (2r+1)^2, C], pos [Q, 3C + 4] (the query frames'
    context, mode "query"); frame [] int32, the index of the next frame.
    """
    if not cfg.with_track_head:
        raise ValueError("the config has no track head (with_track_head=False)")
    t = cfg.track
    track.pyramid(jnp.zeros((*_fmap_hw(cfg, image_hw), 1)), t.corr_levels)  # fails early on too small images
    taps = t.corr_levels * (2 * t.corr_radius + 1) ** 2
    q, c = num_slots, t.features
    return dict(valid=jnp.zeros((q,), bool), query=jnp.zeros((q, 2)), last=jnp.zeros((q, 2)),
                query_frame=jnp.zeros((q,), jnp.int32), feat=jnp.zeros((q, c)), windows=jnp.zeros((q, taps, c)),
                pos=jnp.zeros((q, t.transformer_dim)), frame=jnp.zeros((), jnp.int32))


def queries(num_slots: int, points=None, slots=None, drop=None):
    """Host-side (points [Q, 2], add [Q], drop [Q]) for one step: ``points`` [n, 2] pixels (x, y) go into
    ``slots`` (default 0..n-1); ``drop`` lists slots to free. Nothing given: a step that only tracks."""
    pts = np.zeros((num_slots, 2), np.float32)
    add = np.zeros((num_slots,), bool)
    if points is not None:
        points = np.asarray(points, np.float32).reshape(-1, 2)
        idx = np.arange(len(points)) if slots is None else np.asarray(slots)
        if len(points) > num_slots or len(idx) != len(points):
            raise ValueError(f"{len(points)} points for {num_slots} slots")
        pts[idx], add[idx] = points, True
    dropped = np.zeros((num_slots,), bool)
    if drop is not None:
        dropped[np.asarray(drop)] = True
    return pts, add, dropped


def grid_points(image_hw: tuple[int, int], n: int) -> np.ndarray:
    """An n x n grid of pixel (x, y) points, inset half a cell from the borders."""
    h, w = image_hw
    xs = (np.arange(n) + 0.5) * (w / n) - 0.5
    ys = (np.arange(n) + 0.5) * (h / n) - 0.5
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)


def frame_features(params: dict, cfg: ModelConfig, layers: Float[Array, "k p c2"], collect,
                   image_hw: tuple[int, int]) -> Float[Array, "1 h2 w2 f"]:
    """The current frame's normalised track feature map from the streaming step's collected layers."""
    p = params["track_head"]
    levels = track.level_tokens_from(layers[:, None], collect, cfg)
    return track.normalise_fmaps(p["tracker"], track.feature_maps(p["feature_extractor"], cfg, levels, image_hw))


def step(params: dict, state: dict, layers: Float[Array, "k p c2"], points: Float[Array, "q 2"],
         add: Bool[Array, "q"], drop: Bool[Array, "q"], *, cfg: ModelConfig, image_hw: tuple[int, int],
         mode: str = "query", init: str = "last", collect: tuple[int, ...] | None = None):
    """One frame: (outputs, new state). Outputs: track [Q, 2] pixels, track_vis [Q], track_conf [Q],
    track_valid [Q] (invalid slots repeat their last track)."""
    t = cfg.track
    collect = cfg.collected_layers if collect is None else tuple(collect)
    p = params["track_head"]["tracker"]
    fmap = frame_features(params, cfg, layers, collect, image_hw)
    valid = (state["valid"] & ~drop) | add

    if mode == "upstream":
        query = jnp.where(add[:, None], points, state["query"])
        ctx = track.query_context(t, fmap, query[None])
        coords, vis, conf = track.refine(p, t, ctx, None, None, t.iterations, valid[None])
        out_track, out_vis, out_conf = coords[-1][0, 0], vis[0, 0], conf[0, 0]
        state = {**state, "query": out_track}
    elif mode == "query":
        new = jax.tree_util.tree_map(lambda x: x[0], track.query_context(t, fmap, points[None]))
        pick = lambda a, b: jnp.where(add.reshape(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
        ctx = {k: pick(new[k], state[k]) for k in ("feat", "windows", "pos")}
        query = pick(points, state["query"])
        ctx_b = {**{k: v[None] for k, v in ctx.items()}, "coords": query[None] / np.float32(t.stride)}
        last = pick(points, state["last"])
        start = (last if init == "last" else query)[None, None]
        coords, vis, conf = track.refine(p, t, ctx_b, fmap[:, None], start, t.iterations, valid[None])
        # A slot added on this frame is its own query frame: its track is the query (upstream's pinned frame 0).
        out_track = jnp.where(add[:, None], query, coords[-1][0, 1])
        out_vis = jnp.where(add, vis[0, 0], vis[0, 1])
        out_conf = jnp.where(add, conf[0, 0], conf[0, 1])
        state = {**state, **ctx, "query": query,
                 "query_frame": jnp.where(add, state["frame"], state["query_frame"])}
    else:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    last = jnp.where(valid[:, None], out_track, state["last"])
    out_track = jnp.where(valid[:, None], out_track, last)
    state = {**state, "valid": valid, "last": last, "frame": state["frame"] + 1}
    return dict(track=out_track, track_vis=out_vis, track_conf=out_conf, track_valid=valid), state


def make_step(cfg: ModelConfig, image_hw: tuple[int, int], *, mode: str = "query", init: str = "last",
              collect: tuple[int, ...] | None = None):
    """``step`` compiled for one image size; the state is donated."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if init not in ("last", "query"):
        raise ValueError(f"init must be 'last' or 'query', got {init!r}")
    fn = functools.partial(step, cfg=cfg, image_hw=tuple(image_hw), mode=mode, init=init, collect=collect)
    return jax.jit(fn, donate_argnums=(1,))


def time_heads_per_frame(params: dict, cfg: ModelConfig, image_hw: tuple[int, int], num_points: int = 64,
                         repeats: int = 5, seed: int = 0) -> dict:
    """Median seconds per frame of each head on one frame's collected layers (random tokens): depth+points
    (both DPT heads), camera (one frame, no cache), track feature extractor, tracker ("query" mode step minus
    its feature extractor), and the whole track step. For the model benchmark's table."""
    import time

    from evict3r_jax import model as model_lib
    from evict3r_jax.heads import camera

    collect = cfg.collected_layers
    h, w = image_hw
    p_tokens = cfg.tokens_per_frame(h, w)
    layers = jax.random.normal(jax.random.key(seed), (len(collect), p_tokens, 2 * cfg.embed_dim), jnp.float32)
    pts, add, drop = queries(num_points, grid_points(image_hw, int(np.sqrt(num_points))))
    state = init_state(cfg, image_hw, num_points)
    track_step = make_step(cfg, image_hw, collect=collect)
    _, state = track_step(params, state, layers, pts, add, drop)  # slots filled; later steps only track

    dense = jax.jit(lambda p, x: model_lib.dense_heads(p, cfg, x[:, None], collect, image_hw))
    cam = jax.jit(lambda p, x: camera.camera_head(p["camera_head"], cfg, x[collect.index(cfg.depth - 1)][None],
                                                  camera.clip_trunk_attention(1), None)[0])
    feats = jax.jit(lambda p, x: frame_features(p, cfg, x, collect, image_hw))
    no_add = jnp.zeros_like(add)

    def timed(fn):
        jax.block_until_ready(fn())
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    out = {
        "dense_heads": timed(lambda: dense(params, layers)),
        "camera_head": timed(lambda: cam(params, layers)),
        "track_features": timed(lambda: feats(params, layers)),
        "track_step": timed(lambda: track_step(params, jax.tree_util.tree_map(jnp.copy, state), layers, pts,
                                               no_add, drop)[0]),
    }
    out["tracker"] = max(out["track_step"] - out["track_features"], 0.0)
    return out
