"""Per-component breakdown of one streaming step, JAX beside upstream torch, with counted FLOPs.

    evict3r-jax benchmark --breakdown                                    # mid at 518x392, cache of 16 frames
    STREAMVGGT_SRC=/path/StreamVGGT/src evict3r-jax benchmark --breakdown --frames 16 --threads 2

For each component of the step that processes frame F-1 over a cache holding F-1 earlier frames:

* JAX: the component alone, jitted, on the real parameters and arrays of that step (a cache filled with random
  keys/values of F-1 frames); wall and process-CPU time, the minimum over ``repeats`` calls.
* FLOPs: counted from the component's jaxpr (every ``dot_general`` and ``conv_general_dilated``, scan bodies
  times their trip count, the taken branch of a ``cond``), not from XLA's cost analysis, which counts a loop
  body once.
* Own shapes: each of those matmuls/convolutions timed alone at its shapes; their summed time is what the
  component would take if everything but its matmuls and convolutions were free, so ``jax % of own shapes``
  (own-shapes time / component time) says how near the component runs to the rate its shapes allow here.
* torch: forward hooks on upstream modules during ``inference()`` on the same frames and weights; the times of
  the last frame (whose cache holds the same F-1 frames). The global attention core is
  ``F.scaled_dot_product_attention`` inside the global blocks (upstream's fused kernel); upstream has no key
  statistic, no eviction and no host transfer.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import aggregator, cache, eviction, layers, stream
from evict3r_jax.budgets import Budget
from evict3r_jax.config import ModelConfig
from evict3r_jax.heads import camera, dpt
from evict3r_jax.kernels import cpu_attention

HEAVY_PRIMITIVES = ("dot_general", "conv_general_dilated")


# ------------------------------------------------------------------------------------------------------------------
# FLOPs and the component's own matmul/conv shapes, from its jaxpr
# ------------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class HeavyOp:
    primitive: object
    params: tuple          # sorted (name, value) of the equation's params
    in_avals: tuple        # ShapeDtypeStruct per operand
    flops: int             # per execution


def _op_flops(eqn) -> int:
    out = eqn.outvars[0].aval
    if eqn.primitive.name == "dot_general":
        (lhs_contract, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval
        k = math.prod(lhs.shape[i] for i in lhs_contract)
        return 2 * math.prod(out.shape) * k
    rhs = eqn.invars[1].aval  # conv kernel; dimension_numbers give its layout
    dn = eqn.params["dimension_numbers"]
    kernel_out_dim = dn.rhs_spec[0]
    per_output = math.prod(rhs.shape) // rhs.shape[kernel_out_dim]
    return 2 * math.prod(out.shape) * per_output


def heavy_ops(jaxpr, multiplicity: int = 1, found: dict | None = None) -> dict:
    """{HeavyOp: executions} of every matmul and convolution in a (closed) jaxpr, through nested calls."""
    found = {} if found is None else found
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in HEAVY_PRIMITIVES:
            op = HeavyOp(eqn.primitive, tuple(sorted(eqn.params.items(), key=lambda kv: kv[0])),
                         tuple(jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype) for v in eqn.invars),
                         _op_flops(eqn))
            found[op] = found.get(op, 0) + multiplicity
            continue
        if name == "scan":
            heavy_ops(eqn.params["jaxpr"], multiplicity * eqn.params["length"], found)
        elif name == "cond":  # the most expensive branch: the one a full cache takes
            branches = [heavy_ops(b, multiplicity) for b in eqn.params["branches"]]
            best = max(branches, key=lambda d: sum(op.flops * m for op, m in d.items()))
            for op, m in best.items():
                found[op] = found.get(op, 0) + m
        elif name == "while":
            heavy_ops(eqn.params["body_jaxpr"], multiplicity, found)  # trip count unknown: counted once
        elif name == "ffi_call" and eqn.params["target_name"] in (cpu_attention.TARGET, cpu_attention.TARGET_BF16):
            one, members = _cpu_kernel_as_blocked(eqn)
            heavy_ops(one, multiplicity * members, found)
        else:  # pjit, custom_jvp/vjp, custom_vmap ("call"), remat
            for key in ("jaxpr", "call_jaxpr", "fun_jaxpr", "call"):
                if key in eqn.params:
                    heavy_ops(eqn.params[key], multiplicity, found)
    return found


def _cpu_kernel_as_blocked(eqn):
    """The C++ attention counted as the XLA form it replaces (over the cache: the blocked attention's matmuls
    over every block of the capacity), so FLOPs and own-shape rates compare with that form: one attention per
    member of the call (q [M, h, m, d]) over one slab of keys ([S, h, c, d]). Returns (jaxpr, members)."""
    q, k, v, allowed, _ = (x.aval for x in eqn.invars)
    members = q.shape[0]
    q, k, v = (jax.ShapeDtypeStruct(x.shape[1:], jnp.float32) for x in (q, k, v))
    allowed = jax.ShapeDtypeStruct(allowed.shape[1:], allowed.dtype)
    with_totals = dict(eqn.params["attributes"])["with_totals"]
    block = cache.attention_block(k.shape[1], cache.ATTENTION_BLOCK)
    if k.shape[1] % block:  # an unmasked frame/DINOv2 attention (layers.attend): the materialised form
        return jax.make_jaxpr(layers._materialised_attention)(q, k, v), members
    return jax.make_jaxpr(lambda *xs: layers.blocked_attention(*xs, block, with_totals))(q, k, v, allowed), members


def _time(fn: Callable, args: tuple, repeats: int) -> tuple[float, float]:
    """(min wall ms, min process-CPU ms) over ``repeats`` calls after one untimed call."""
    jax.block_until_ready(fn(*args))
    wall, cpu = [], []
    for _ in range(repeats):
        s, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - s)
        cpu.append(time.process_time() - c)
    return 1e3 * min(wall), 1e3 * min(cpu)


_ISOLATED_CACHE: dict = {}


def isolated_ms(op: HeavyOp, repeats: int) -> float:
    """Wall ms of one matmul/convolution alone at its shapes (random operands), cached per shape."""
    if op not in _ISOLATED_CACHE:
        rng = np.random.default_rng(0)
        args = tuple(jnp.asarray(rng.standard_normal(a.shape), a.dtype) for a in op.in_avals)
        fn = jax.jit(lambda *xs: op.primitive.bind(*xs, **dict(op.params)))
        _ISOLATED_CACHE[op] = _time(fn, args, repeats)[0]
    return _ISOLATED_CACHE[op]


# ------------------------------------------------------------------------------------------------------------------
# The JAX components of one step
# ------------------------------------------------------------------------------------------------------------------

def filled_state(cfg: ModelConfig, hw: tuple[int, int], cached_frames: int, *, seed: int = 0) -> cache.StreamState:
    """A state whose KV and camera caches hold ``cached_frames`` frames of random keys/values (cost does not
    depend on the values), with capacity for one more frame, as the stream's step ``cached_frames`` sees it."""
    n = cfg.tokens_per_frame(*hw)
    state = stream.init_state(cfg, hw, capacity_frames=cached_frames + 1)
    rng = np.random.default_rng(seed)
    used = cached_frames * n
    kv = state.kv

    def fill(a, count):  # random keys/values in the first ``count`` slots of a [layers, heads, slots, dim] cache
        return a.at[:, :, :count].set(jnp.asarray(rng.standard_normal((*a.shape[:2], count, a.shape[3])), a.dtype))

    slot = jnp.arange(kv.valid.shape[1])
    frame_id = jnp.where(slot < used, slot // n, -1).astype(jnp.int32)
    kv = cache.KVCache(k=fill(kv.k, used), v=fill(kv.v, used), valid=jnp.broadcast_to(slot < used, kv.valid.shape),
                       frame_id=jnp.broadcast_to(frame_id, kv.valid.shape),
                       token_id=jnp.broadcast_to(jnp.where(slot < used, slot % n, -1), kv.valid.shape))
    cam = state.camera
    cam_used = cached_frames * cfg.camera_iterations
    cam_slot = jnp.arange(cam.valid.shape[0])
    cam = cache.CameraCache(k=fill(cam.k, cam_used), v=fill(cam.v, cam_used),
                            valid=cam_slot < cam_used,
                            frame_id=jnp.where(cam_slot < cam_used, cam_slot // cfg.camera_iterations, -1),
                            iteration=jnp.where(cam_slot < cam_used, cam_slot % cfg.camera_iterations, -1))
    return cache.StreamState(kv=kv, camera=cam, eviction=state.eviction, step=jnp.int32(cached_frames))


def jax_components(params: dict, cfg: ModelConfig, frame, state: cache.StreamState,
                   key_block: int = stream.DEFAULT_KEY_BLOCK) -> list[tuple[str, Callable, tuple]]:
    """(name, function, arguments) for each component of the step, on that step's real inputs (the caller jits)."""
    h, w, _ = frame.shape
    pa = params["aggregator"]
    pos = aggregator.token_positions(cfg, h, w)
    t = state.step
    tokens = aggregator.embed_frames(pa, cfg, frame[None], (t == 0)[None])[None]           # [1, 1, p, d]
    n = tokens.shape[2]
    heads = cfg.num_heads

    def embed(pa, frame):
        return aggregator.embed_frames(pa, cfg, frame[None], jnp.zeros((1,), bool))

    def frame_blocks(blocks, x):
        return jax.lax.scan(lambda x, bp: (aggregator.frame_block(bp, cfg, x, pos), None), x, blocks)[0]

    def global_blocks(with_stats):
        def run(blocks, x, kv):
            attention = cache.global_attention_over_cache(t, key_block, with_stats)

            def body(carry, xs):
                x, st = carry
                bp, layer = xs
                return aggregator.global_block(bp, cfg, x, pos, attention, layer, st), None
            stats0 = jnp.zeros(kv.valid.shape, jnp.float32)
            (x, st), _ = jax.lax.scan(body, (x, (kv, stats0)), (blocks, jnp.arange(cfg.depth)))
            return x, st[1]
        return run

    # The attention core alone: q of the frame against every layer's cache (new keys already written).
    rng = np.random.default_rng(1)
    q = jnp.asarray(rng.standard_normal((cfg.depth, heads, n, cfg.head_dim)), jnp.float32)
    kv_after = state.kv
    n_cached = int(np.asarray(state.kv.valid[0]).sum())
    kv_after = dataclasses.replace(kv_after, valid=kv_after.valid.at[:, n_cached:n_cached + n].set(True))
    capacity = kv_after.valid.shape[1]

    attention_fn = cache.cache_attention_fn()  # the kernel the step uses on this backend

    def attention_core(with_stats):
        def run(q, k, v, valid):
            def body(_, xs):
                return None, attention_fn(*xs, cache.attention_block(capacity, key_block), with_stats)
            return jax.lax.scan(body, None, (q, k, v, valid))[1]
        return run

    collect = cfg.collected_layers
    layer_out = jnp.asarray(rng.standard_normal((len(collect), 1, n, 2 * cfg.embed_dim)), jnp.float32)
    cam_slots = jnp.arange(cfg.camera_iterations) + int(np.asarray(state.camera.valid).sum())

    def camera_head(p, last, cam):
        return camera.camera_head(p, cfg, last[None], cache.camera_attention_over_cache(cam_slots, t, "upstream"),
                                  cam)[0]

    def dense_head(activation):
        def run(p, layer_out):
            levels = [layer_out[collect.index(i)][:, cfg.num_special_tokens:] for i in cfg.dpt_layers]
            return dpt.dpt_head(p, cfg, levels, (h, w), activation)
        return run

    stats_full = jnp.asarray(rng.uniform(0, 1, kv_after.valid.shape), jnp.float32)
    pol = eviction.get_policy("evict3r")
    # A budget that evicts and fits the capacity with a frame to spare (at least frame 0, which is protected).
    budget_tokens = max(n, min(max(2 * n, capacity // 3), capacity - n))
    ev_state = stream.init_state(cfg, (h, w), policy="evict3r", budget=Budget.tokens(budget_tokens),
                                 capacity_tokens=capacity).eviction

    def evict(kv, ev, stats):
        return stream.apply_eviction(pol, kv, ev, stats, t, n, cfg.num_special_tokens)[0].valid

    comps = [
        ("patch embed" + (" (DINOv2)" if cfg.patch_embed == "dinov2" else " (conv)"), embed, (pa, frame)),
        ("frame blocks", frame_blocks, (pa["frame_blocks"], tokens)),
        ("global blocks (no statistic)", global_blocks(False), (pa["global_blocks"], tokens, state.kv)),
        ("global blocks (with statistic)", global_blocks(True), (pa["global_blocks"], tokens, state.kv)),
        ("  global attention core", attention_core(False), (q, kv_after.k, kv_after.v, kv_after.valid)),
        ("  attention core + key statistic", attention_core(True), (q, kv_after.k, kv_after.v, kv_after.valid)),
        ("eviction (evict3r rank and select)", evict, (kv_after, ev_state, stats_full)),
        ("camera head", camera_head, (params["camera_head"], layer_out[collect.index(cfg.depth - 1)],
                                      state.camera)),
        ("depth head", dense_head("exp"), (params["depth_head"], layer_out)),
        ("point head", dense_head("inv_log"), (params["point_head"], layer_out)),
    ]
    if "track_head" in params:  # the tracker as the tool runs it: query mode, an 8 x 8 grid of frame-0 points
        from evict3r_jax import track_stream

        track_layers = layer_out[:, 0]
        pts, add, drop = track_stream.queries(64, track_stream.grid_points((h, w), 8))
        track_state = track_stream.init_state(cfg, (h, w), 64)
        track_step = track_stream.make_step(cfg, (h, w), collect=collect)
        _, track_state = track_step(params, track_state, track_layers, pts, add, drop)  # slots filled
        comps += [
            ("track feature extractor", lambda p, x: track_stream.frame_features(p, cfg, x, collect, (h, w)),
             (params, track_layers)),
            ("track step (64 points, query mode)",
             lambda p, st, x: track_stream.step(p, st, x, pts, jnp.zeros_like(add), drop, cfg=cfg, image_hw=(h, w),
                                                collect=collect)[0], (params, track_state, track_layers)),
        ]
    return comps


def measure_jax(params: dict, cfg: ModelConfig, hw: tuple[int, int], cached_frames: int, repeats: int = 3,
                seed: int = 0) -> list[dict]:
    """Time every component, count its FLOPs and time its own matmul/conv shapes alone."""
    from evict3r_jax.benchmarks.streaming import random_frames

    frame = jnp.asarray(random_frames(1, *hw, seed + 1)[0])
    state = filled_state(cfg, hw, cached_frames, seed=seed)
    rows = []
    for name, fn, args in jax_components(params, cfg, frame, state):
        jitted = jax.jit(fn)
        ops = heavy_ops(jax.make_jaxpr(fn)(*args))
        wall, cpu = _time(jitted, args, repeats)
        flops = sum(op.flops * m for op, m in ops.items())
        own = sum(isolated_ms(op, repeats) * m for op, m in ops.items())
        rows.append(dict(name=name, jax_ms=wall, jax_cpu_ms=cpu, gflop=flops / 1e9, own_shapes_ms=own))
    # The whole step as the stream runs it, and the host transfer of its outputs.
    step_fn = stream.make_step(cfg)
    out, st = step_fn(params, filled_state(cfg, hw, cached_frames, seed=seed), frame)
    jax.block_until_ready(out)
    walls, cpus, host = [], [], []
    for _ in range(repeats):
        st = filled_state(cfg, hw, cached_frames, seed=seed)
        jax.block_until_ready(st)
        s, c = time.perf_counter(), time.process_time()
        out, st = step_fn(params, st, frame)
        jax.block_until_ready(out)
        walls.append(time.perf_counter() - s)
        cpus.append(time.process_time() - c)
        s = time.perf_counter()
        jax.device_get({k: v for k, v in out.items()})
        host.append(time.perf_counter() - s)
    rows.append(dict(name="host transfer of the outputs", jax_ms=1e3 * min(host), jax_cpu_ms=None, gflop=0.0,
                     own_shapes_ms=0.0))
    rows.append(dict(name="whole step (jit, as streamed)", jax_ms=1e3 * min(walls), jax_cpu_ms=1e3 * min(cpus),
                     gflop=None, own_shapes_ms=None))
    return rows


# ------------------------------------------------------------------------------------------------------------------
# Upstream torch, by forward hooks during inference()
# ------------------------------------------------------------------------------------------------------------------

def measure_torch(model, frames: np.ndarray) -> dict[str, tuple[float, float]]:
    """(wall ms, process-CPU ms) per component in the last frame of upstream ``inference`` over ``frames``."""
    import torch
    import torch.nn.functional as F

    agg = model.aggregator
    per_frame: list[dict] = []
    current: dict = {}
    starts: dict = {}
    in_global = [False]

    def add(name, wall0, cpu0):
        wall, cpu = current.get(name, (0.0, 0.0))
        current[name] = (wall + 1e3 * (time.perf_counter() - wall0), cpu + 1e3 * (time.process_time() - cpu0))

    def timed(name, module):
        def pre(mod, args, kwargs=None):
            starts[id(mod)] = (time.perf_counter(), time.process_time())
            if name == "global blocks":
                in_global[0] = True

        def post(mod, args, out):
            add(name, *starts[id(mod)])
            if name == "global blocks":
                in_global[0] = False
        return [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    frame_starts: list[tuple[float, float]] = []

    def frame_start(mod, args, kwargs=None):
        if current:
            per_frame.append(dict(current))
        current.clear()
        frame_starts.append((time.perf_counter(), time.process_time()))

    handles = [agg.register_forward_pre_hook(frame_start)]
    handles += timed("patch embed", agg.patch_embed)
    for blk in agg.frame_blocks:
        handles += timed("frame blocks", blk)
    for blk in agg.global_blocks:
        handles += timed("global blocks", blk)
    handles += timed("camera head", model.camera_head)
    handles += timed("depth head", model.depth_head)
    handles += timed("point head", model.point_head)
    sdpa = F.scaled_dot_product_attention

    def timed_sdpa(*args, **kwargs):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        out = sdpa(*args, **kwargs)
        if in_global[0]:
            add("global attention core", wall0, cpu0)
        return out

    views = [{"img": torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1)))[None]} for f in frames]
    F.scaled_dot_product_attention = timed_sdpa
    try:
        with torch.no_grad():
            model.inference(views[:2])  # warm-up
            per_frame.clear()
            current.clear()
            frame_starts.clear()
            model.inference(views)
            wall1, cpu1 = time.perf_counter(), time.process_time()
    finally:
        F.scaled_dot_product_attention = sdpa
        for hnd in handles:
            hnd.remove()
    per_frame.append(dict(current))
    last = per_frame[-1]
    # The last frame from its aggregator call to the return of inference(): the whole step over the same cache.
    last["whole step (last frame of inference())"] = (1e3 * (wall1 - frame_starts[-1][0]),
                                                      1e3 * (cpu1 - frame_starts[-1][1]))
    return last


# ------------------------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------------------------

TORCH_NAME = {"frame blocks": "frame blocks", "global blocks (no statistic)": "global blocks",
              "  global attention core": "global attention core", "camera head": "camera head",
              "depth head": "depth head", "point head": "point head",
              "whole step (jit, as streamed)": "whole step (last frame of inference())"}


def torch_key(name: str) -> str | None:
    """The torch row that times the same work as a JAX row (None where upstream has no such part)."""
    return "patch embed" if name.startswith("patch embed") else TORCH_NAME.get(name)


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_breakdown(rows: list[dict], torch_ms: dict | None, header: str) -> str:
    """The table: wall ms and process-CPU ms per side (CPU time is the steadier figure on a shared machine),
    torch/JAX ratios of both, FLOPs and rates."""
    lines = [header,
             "| component | JAX ms | JAX CPU ms | torch ms | torch CPU ms | torch/JAX wall | torch/JAX CPU | GFLOP "
             "| JAX GFLOP/s | own shapes alone GFLOP/s | JAX % of own shapes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        key = torch_key(r["name"])
        t_wall, t_cpu = torch_ms.get(key, (None, None)) if (torch_ms and key) else (None, None)
        g, own, ms, cpu = r["gflop"], r["own_shapes_ms"], r["jax_ms"], r["jax_cpu_ms"]
        lines.append("| " + " | ".join([
            r["name"], _fmt(ms, ".1f"), _fmt(cpu, ".1f"), _fmt(t_wall, ".1f"), _fmt(t_cpu, ".1f"),
            _fmt(t_wall / ms if t_wall else None, ".2f"), _fmt(t_cpu / cpu if t_cpu and cpu else None, ".2f"),
            _fmt(g, ".2f"), _fmt(g / ms * 1e3 if g else None, ".0f"), _fmt(g / own * 1e3 if g and own else None, ".0f"),
            _fmt(100 * own / ms if own else None, ".0f") + ("%" if own else "")]) + " |")
    return "\n".join(lines)


def run_breakdown(cfg: ModelConfig, params: dict, hw: tuple[int, int], frames: int, torch_model=None,
                  repeats: int = 3, seed: int = 0, print_fn=print) -> dict:
    """The breakdown of the step over a cache of ``frames - 1`` frames, both sides, printed as a table."""
    from evict3r_jax.benchmarks.streaming import random_frames

    rows = measure_jax(params, cfg, hw, frames - 1, repeats, seed)
    torch_ms = measure_torch(torch_model, random_frames(frames, *hw, seed + 1)) if torch_model is not None else None
    header = (f"Breakdown of the step for frame {frames - 1} (cache of {frames - 1} frames), {hw[1]} wide x {hw[0]} "
              f"high; JAX: each component jitted alone on that step's arrays, min of {repeats}; torch: hooks in "
              "upstream inference(), that frame")
    print_fn(format_breakdown(rows, torch_ms, header))
    return dict(rows=rows, torch_ms=torch_ms)
