"""Where the bf16 mode's error enters: each side's bf16 run against the same side's float32, tensor by tensor.

    python -m evict3r_jax.benchmarks.bf16_drift --upstream-src /path/StreamVGGT/src --preset mid --frames 16
    python -m evict3r_jax.benchmarks.bf16_drift --preset tiny --height 42 --width 56 --frames 4   # JAX side only
    ... --budget 0.5      # also under an evict3r budget (JAX): bf16 vs f32 outputs and the retained tokens' overlap

Both sides stream the same frames through the same weights (upstream's seeded default initialisation, converted
with our converter, as ``benchmarks.streaming`` does). The JAX bf16 mode is ``model.cast_params`` plus a bf16 KV
cache; upstream's is its aggregator under CPU bf16 autocast with the heads in float32
(``streaming._aggregator_under_autocast``). The taps, in the order a frame flows (same names on both sides):

  patch_tokens       the patch embedding's output (DINOv2 ``x_norm_patchtokens`` or the conv's)
  dino/{i}           each DINOv2 block's output (a DINOv2 patch embed only)
  frame/{l}          frame block l's output and
  global/{l}         global block l's output: the two halves of upstream's ``output_list[l]``
  camera_input       the last layer's camera token, what the camera head reads
  cache_k/{l}        the keys and values global layer l attends over at the last frame: keys after k_norm and
  cache_v/{l}        RoPE, each side's bf16 run rounded to the bf16 its attention reads
  depth ... pose_enc the outputs

The error of a tensor is max |bf16 - f32| / max |f32| over all frames (``streaming.rel_err``); the table puts the
two sides' errors side by side and marks the first tensor where ours exceeds upstream's. The upstream package
is imported from the given path at run time; nothing of it is copied here.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import aggregator, cache, dinov2, layers, stream
from evict3r_jax import config as config_lib
from evict3r_jax import model as model_lib
from evict3r_jax.benchmarks import streaming
from evict3r_jax.budgets import Budget
from evict3r_jax.config import ModelConfig

OUTPUTS = streaming.OUTPUTS


def tap_names(cfg: ModelConfig) -> list[str]:
    """Every tap in flow order."""
    dino = [f"dino/{i}" for i in range(cfg.dino.depth)] if cfg.patch_embed == "dinov2" else []
    blocks = [f"{kind}/{l}" for l in range(cfg.depth) for kind in ("frame", "global")]
    kv = [f"cache_{kv}/{l}" for l in range(cfg.depth) for kv in ("k", "v")]
    return [*dino, "patch_tokens", *blocks, "camera_input", *kv, *OUTPUTS]


# ------------------------------------------------------------------------------------------------------------------
# JAX side
# ------------------------------------------------------------------------------------------------------------------

def _dino_block_outputs(p_agg: dict, cfg: ModelConfig, frame):
    """Each DINOv2 block's output for one frame [h, w, 3], the blocks run one by one (``layers.block``, as the
    encoder's scan runs them)."""
    d = cfg.dino
    x = (frame[None] - jnp.asarray(aggregator.RESNET_MEAN, frame.dtype)) / jnp.asarray(aggregator.RESNET_STD,
                                                                                       frame.dtype)
    x = dinov2.dino_input_tokens(p_agg["patch_embed"], d, x, cfg.patch_size)
    outs = []
    for i in range(d.depth):
        bp = jax.tree_util.tree_map(lambda a: a[i], p_agg["patch_embed"]["blocks"])
        x, _ = layers.block(bp, x, num_heads=d.num_heads, eps=1e-6, core=layers.plain_core())
        outs.append(x[0])
    return outs


def _ordered_cache(kv: cache.KVCache, tokens_per_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Valid keys and values [L, H, tokens, Dh] (float32) in (frame, token) order, as upstream concatenates them."""
    k, v = (np.asarray(cache.from_storage(x).astype(jnp.float32)) for x in (kv.k, kv.v))
    valid, order = np.asarray(kv.valid), np.asarray(kv.frame_id) * tokens_per_frame + np.asarray(kv.token_id)
    ks, vs = [], []
    for l in range(k.shape[0]):
        slots = np.nonzero(valid[l])[0]
        slots = slots[np.argsort(order[l, slots])]
        ks.append(k[l][:, slots])
        vs.append(v[l][:, slots])
    return np.stack(ks), np.stack(vs)


def jax_taps(params: dict, cfg: ModelConfig, frames: np.ndarray, dtype=jnp.float32, *, policy: str = "none",
             budget: Budget | None = None) -> dict:
    """Every tap of a JAX stream (lists over frames; the cache taps of the last frame, without a budget), and,
    under a ``budget``, ``retained`` [L, frames, tokens] after the last frame instead of the cache taps."""
    n, h, w, _ = frames.shape
    dtype = jnp.dtype(dtype)
    if dtype != jnp.float32:
        params = model_lib.cast_params(params, dtype)
    p_agg = params["aggregator"]
    step_fn = stream.make_step(cfg, policy=policy, collect=tuple(range(cfg.depth)))
    if budget is None:
        state = stream.init_state(cfg, (h, w), capacity_frames=n, dtype=dtype)
    else:
        state = stream.init_state(cfg, (h, w), policy=policy, budget=budget, horizon_frames=n, dtype=dtype)
    patch_fn = jax.jit(lambda p, f: aggregator.patch_tokens(p, cfg, f[None])[0])
    dino_fn = jax.jit(lambda p, f: _dino_block_outputs(p, cfg, f)) if cfg.patch_embed == "dinov2" else None
    taps: dict[str, list] = {name: [] for name in tap_names(cfg)}
    c = cfg.embed_dim
    for f in frames:
        f = jnp.asarray(f)
        taps["patch_tokens"].append(np.asarray(patch_fn(p_agg, f).astype(jnp.float32)))
        if dino_fn is not None:
            for i, x in enumerate(dino_fn(p_agg, f)):
                taps[f"dino/{i}"].append(np.asarray(x.astype(jnp.float32)))
        out, state = step_fn(params, state, f)
        lay = np.asarray(out["layers"].astype(jnp.float32))  # [depth, p, 2c]
        for l in range(cfg.depth):
            taps[f"frame/{l}"].append(lay[l, :, :c])
            taps[f"global/{l}"].append(lay[l, :, c:])
        taps["camera_input"].append(lay[-1, 0])
        for k in OUTPUTS:
            taps[k].append(np.asarray(out[k]))
    if budget is None:  # under a budget the layers keep different tokens (and bf16 others than f32): no cache taps
        ks, vs = _ordered_cache(state.kv, cfg.tokens_per_frame(h, w))
        for l in range(cfg.depth):
            taps[f"cache_k/{l}"], taps[f"cache_v/{l}"] = [ks[l]], [vs[l]]
    else:
        taps["retained"] = np.asarray(cache.retained_token_mask(state.kv, n, cfg.tokens_per_frame(h, w)))
    return taps


# ------------------------------------------------------------------------------------------------------------------
# Upstream side
# ------------------------------------------------------------------------------------------------------------------

def upstream_taps(model, cfg: ModelConfig, frames: np.ndarray, bf16: bool) -> dict:
    """Every tap of upstream ``inference`` over the frames (its aggregator under CPU bf16 autocast when ``bf16``).

    The cache taps are what each global layer's ``scaled_dot_product_attention`` receives at the last frame (all
    frames' keys, after k_norm and RoPE, and values), rounded to bf16 in the bf16 run as autocast does there."""
    import torch
    import torch.nn.functional as F

    agg = model.aggregator
    taps: dict[str, list] = {name: [] for name in tap_names(cfg)}
    c, n_frames = cfg.embed_dim, len(frames)
    f32 = lambda t: t.detach().float().numpy()  # noqa: E731
    state = dict(frame=0, layer=None)
    hooks = []

    def patch_hook(mod, args, out):
        out = out["x_norm_patchtokens"] if isinstance(out, dict) else out
        taps["patch_tokens"].append(f32(out[0]))

    hooks.append(agg.patch_embed.register_forward_hook(patch_hook))
    if cfg.patch_embed == "dinov2":
        for i, blk in enumerate(agg.patch_embed.blocks):
            hooks.append(blk.register_forward_hook(lambda mod, args, out, i=i: taps[f"dino/{i}"].append(f32(out[0]))))
    for l, blk in enumerate(agg.global_blocks):
        hooks.append(blk.register_forward_pre_hook(lambda mod, args, l=l: state.update(layer=l)))
        hooks.append(blk.register_forward_hook(lambda mod, args, out: state.update(layer=None)))

    sdpa = F.scaled_dot_product_attention

    def recording_sdpa(q, k, v, *args, **kwargs):
        if state["layer"] is not None and state["frame"] == n_frames - 1:
            rnd = (lambda t: t.to(torch.bfloat16)) if bf16 else (lambda t: t)
            taps[f"cache_k/{state['layer']}"].append(f32(rnd(k)[0]))
            taps[f"cache_v/{state['layer']}"].append(f32(rnd(v)[0]))
        return sdpa(q, k, v, *args, **kwargs)

    forward = agg.forward

    def recording_forward(*args, **kwargs):
        out = forward(*args, **kwargs)
        for l, t in enumerate(out[0]):
            t = f32(t[0, 0])  # [p, 2c]
            taps[f"frame/{l}"].append(t[:, :c])
            taps[f"global/{l}"].append(t[:, c:])
        taps["camera_input"].append(f32(out[0][-1][0, 0, 0]))
        state["frame"] += 1
        return out

    agg.forward = recording_forward
    undo = streaming._aggregator_under_autocast(model) if bf16 else (lambda: None)
    F.scaled_dot_product_attention = recording_sdpa
    try:
        views = [{"img": torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1)))[None]} for f in frames]
        with torch.no_grad():
            res = model.inference(views)
    finally:
        F.scaled_dot_product_attention = sdpa
        undo()
        agg.forward = forward
        for hk in hooks:
            hk.remove()
    for r in res.ress:
        taps["depth"].append(f32(r["depth"][0, ..., 0]))
        taps["depth_conf"].append(f32(r["depth_conf"][0]))
        taps["world_points"].append(f32(r["pts3d_in_other_view"][0]))
        taps["world_points_conf"].append(f32(r["conf"][0]))
        taps["pose_enc"].append(f32(r["camera_pose"][0]))
    return taps


# ------------------------------------------------------------------------------------------------------------------
# Errors and the table
# ------------------------------------------------------------------------------------------------------------------

def tap_errors(low: dict, ref: dict, names: list[str]) -> dict[str, float]:
    """rel_err of every tap (all frames stacked) of a bf16 run against its float32 run."""
    return {k: streaming.rel_err(np.stack(low[k]), np.stack(ref[k])) for k in names if low.get(k)}


def rms_rel_err(low, ref) -> float:
    """||bf16 - f32|| / ||f32|| over all elements: the error of the whole tensor, where ``rel_err`` is that of its
    one worst element (a single rounding draw, which decides the max-based figure of a small output)."""
    low, ref = np.asarray(low, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(low - ref) / max(np.linalg.norm(ref), 1e-30))


def output_rms_errors(low: dict, ref: dict) -> dict[str, float]:
    return {k: rms_rel_err(np.stack(low[k]), np.stack(ref[k])) for k in OUTPUTS}


def per_frame_errors(low: dict, ref: dict, name: str) -> list[float]:
    """How the error of one tap grows along the stream: rel_err frame by frame."""
    return [streaming.rel_err(a, b) for a, b in zip(low[name], ref[name])]


def retained_overlap(low: np.ndarray, ref: np.ndarray) -> dict:
    """The tokens both runs retain as a share of those the float32 run retains: per layer and over all layers."""
    both, kept = (low & ref).sum((1, 2)), ref.sum((1, 2))
    return dict(per_layer=(both / np.maximum(kept, 1)).tolist(), all=float(both.sum() / max(kept.sum(), 1)),
                kept_f32=kept.tolist(), kept_bf16=low.sum((1, 2)).tolist())


def format_table(ours: dict[str, float], theirs: dict[str, float] | None) -> str:
    """The per-tensor table; with upstream, the ratio and a mark on the first tensor where ours is larger."""
    if theirs is None:
        return "\n".join(["| tensor | JAX bf16 vs f32 |", "|---|---|"]
                         + [f"| {k} | {v:.2e} |" for k, v in ours.items()])
    lines = ["| tensor | JAX bf16 vs f32 | upstream bf16 vs f32 | ratio |", "|---|---|---|---|"]
    first = next((k for k in ours if k in theirs and ours[k] > theirs[k]), None)
    for k, v in ours.items():
        if k not in theirs:
            continue
        mark = " **first above**" if k == first else ""
        lines.append(f"| {k} | {v:.2e} | {theirs[k]:.2e} | {v / max(theirs[k], 1e-30):.2f}{mark} |")
    return "\n".join(lines)


def run(cfg: ModelConfig, *, height: int, width: int, frames: int, seed: int = 0, upstream_src: str | None = None,
        threads: int = 2, budget: float | None = None, print_fn=print) -> dict:
    """Both sides' taps in float32 and bf16, their errors, the table; with ``budget`` (a fraction of the stream's
    tokens) the JAX streams under evict3r too."""
    config_lib.check_image_size(cfg, height, width)
    imgs = streaming.random_frames(frames, height, width, seed + 1)
    names = tap_names(cfg)
    result: dict = dict(height=height, width=width, frames=frames, seed=seed)
    torch_model = None
    if upstream_src:
        import torch

        torch.set_num_threads(threads)
        torch_model = streaming.build_upstream_model(upstream_src, cfg, seed)
        params = streaming.upstream_params(torch_model, cfg)
    else:
        params = model_lib.init_params(cfg, seed=seed)
    ref = jax_taps(params, cfg, imgs)
    low = jax_taps(params, cfg, imgs, jnp.bfloat16)
    result["jax"] = tap_errors(low, ref, names)
    result["jax_rms"] = output_rms_errors(low, ref)
    last = f"global/{cfg.depth - 1}"
    result["jax_per_frame"] = {k: per_frame_errors(low, ref, k) for k in (last, "pose_enc")}
    del ref, low
    if torch_model is not None:
        ref = upstream_taps(torch_model, cfg, imgs, bf16=False)
        low = upstream_taps(torch_model, cfg, imgs, bf16=True)
        result["upstream"] = tap_errors(low, ref, names)
        result["upstream_rms"] = output_rms_errors(low, ref)
        result["upstream_per_frame"] = {k: per_frame_errors(low, ref, k) for k in (last, "pose_enc")}
        del ref, low
    if budget is not None:
        b = Budget.fraction(budget, frames)
        ref = jax_taps(params, cfg, imgs, policy="evict3r", budget=b)
        low = jax_taps(params, cfg, imgs, jnp.bfloat16, policy="evict3r", budget=b)
        result["budget"] = dict(fraction=budget, outputs=tap_errors(low, ref, list(OUTPUTS)),
                                outputs_rms=output_rms_errors(low, ref),
                                overlap=retained_overlap(low["retained"], ref["retained"]))
    print_fn(format_report(result))
    return result


def format_report(r: dict) -> str:
    lines = [f"bf16 against float32, tensor by tensor: {r['frames']} frames of {r['width']}x{r['height']} (W x H); "
             "max |bf16 - f32| / max |f32| over all frames", format_table(r["jax"], r.get("upstream")),
             "the outputs' error as ||bf16 - f32|| / ||f32|| over all elements",
             format_table(r["jax_rms"], r.get("upstream_rms"))]
    for side in ("jax", "upstream"):
        if f"{side}_per_frame" in r:
            for k, errs in r[f"{side}_per_frame"].items():
                lines.append(f"{side} {k} per frame: " + " ".join(f"{e:.1e}" for e in errs))
    if "budget" in r:
        b = r["budget"]
        lines.append(f"under evict3r, budget P={b['fraction']} (JAX bf16 vs JAX f32): "
                     + ", ".join(f"{k} {v:.2e}" for k, v in b["outputs"].items()))
        lines.append(f"retained tokens in both runs / retained by f32: {b['overlap']['all']:.4f} "
                     f"(per layer {', '.join(f'{x:.3f}' for x in b['overlap']['per_layer'])})")
    return "\n".join(lines)


def seeds_summary(results: list[dict]) -> str:
    """Ours over upstream's error per output and seed (max-based and rms), and their geometric means: the
    comparison one rounding draw cannot decide."""
    lines = ["ours / upstream per output over seeds (max-based; rms), geometric mean last",
             "| output | " + " | ".join(f"seed {r['seed']}" for r in results) + " | geo. mean |",
             "|---|" + "---|" * (len(results) + 1)]
    for k in OUTPUTS:
        ratios = [(r["jax"][k] / r["upstream"][k], r["jax_rms"][k] / r["upstream_rms"][k]) for r in results]
        geo = np.exp(np.mean(np.log(ratios), axis=0))
        lines.append(f"| {k} | " + " | ".join(f"{a:.2f}; {b:.2f}" for a, b in ratios) + f" | {geo[0]:.2f}; {geo[1]:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="mid", choices=sorted(config_lib.PRESETS))
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0, help="seed of the weights (frames: seed + 1)")
    ap.add_argument("--seeds", type=lambda t: [int(x) for x in t.split(",")],
                    help="several seeds, comma-separated: each one's report, then ours / upstream per output and "
                         "seed (needs --upstream-src)")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--upstream-src", help="upstream StreamVGGT src/ folder (without it: JAX side only)")
    ap.add_argument("--budget", type=float, help="also stream under evict3r with this fraction P of the tokens")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    cfg = config_lib.preset(args.preset)
    if cfg.with_track_head:
        cfg = cfg.replace(with_track_head=False)  # upstream's inference here runs without the track head
    if args.seeds and not args.upstream_src:
        ap.error("--seeds compares with upstream: give --upstream-src")
    try:
        rs = [run(cfg, height=args.height, width=args.width, frames=args.frames, seed=seed,
                  upstream_src=args.upstream_src, threads=args.threads, budget=args.budget)
              for seed in (args.seeds or [args.seed])]
    except (ValueError, FileNotFoundError) as e:
        print(f"bf16_drift: {e}", file=sys.stderr)
        return 2
    r = rs[0] if len(rs) == 1 else rs
    if len(rs) > 1:
        print(seeds_summary(rs))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(r, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
