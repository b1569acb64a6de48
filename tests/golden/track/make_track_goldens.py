#!/usr/bin/env python
"""Golden vectors for the JAX track head, made by running the UPSTREAM StreamVGGT torch code.

Usage:
    python tests/golden/track/make_track_goldens.py --upstream-src /path/to/StreamVGGT/src --out tests/golden/track

Like tests/golden/make_goldens.py (whose import machinery, model assembly, seeded re-initialisation and image
generator it reuses) this file contains no upstream code: it imports upstream modules from --upstream-src, builds
small instances, re-initialises them, calls them and saves inputs and outputs. See README.md next to it.

Files written:
    track_conv.npz / .json   tiny_conv's model (weights in ../tiny_conv.npz) + a track head with 6 correlation
                             levels, 112x140 (the last level is 1x2), S=3; clip forward and streaming inference
    track_dino.npz / .json   tiny_dino's model (weights in ../tiny_dino.npz) + a track head with 3 levels,
                             radius 3 and 3 update-former layers, 56x84; clip forward with B=2 (S=4) and
                             streaming inference of the first sequence
    track_ops.npz / .json    per-op goldens: bilinear_sampler (zeros / border padding, points outside, 1-pixel
                             maps), sample_features4d, CorrBlock.corr_sample, get_2d_embedding,
                             get_2d_sincos_pos_embed and a BaseTrackerPredictor on random feature maps
"""

import argparse
import copy
import hashlib
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import make_goldens as mg  # noqa: E402

CONFIGS = {
    "track_conv": dict(
        base="tiny_conv", track_seed=5000, image_seed=5001, query_seed=5002,
        batch=1, frames=3, height=112, width=140, num_queries=8,
        feature_extractor=dict(features=16, out_channels=[8, 16, 32, 32], intermediate_layer_idx=[0, 1, 2, 3]),
        tracker=dict(stride=2, corr_levels=6, corr_radius=4, latent_dim=16, hidden_size=32, use_spaceatt=True,
                     depth=2, max_scale=518, predict_conf=True),
        updateformer=dict(num_heads=4, num_virtual_tracks=8),
        iters=4, flow_head_scale=0.3,
    ),
    "track_dino": dict(
        base="tiny_dino", track_seed=6000, image_seed=6001, query_seed=6002,
        batch=2, frames=4, height=56, width=84, num_queries=6,
        feature_extractor=dict(features=8, out_channels=[8, 16, 24, 24], intermediate_layer_idx=[0, 1, 1, 2]),
        tracker=dict(stride=2, corr_levels=3, corr_radius=3, latent_dim=8, hidden_size=24, use_spaceatt=True,
                     depth=3, max_scale=518, predict_conf=True),
        updateformer=dict(num_heads=2, num_virtual_tracks=4),
        iters=4,
    ),
}

# The flow embedding's frequencies reach ~1000 rad/px, so with generic random weights the refinement is chaotic:
# an ulp of difference in the coordinates grows ~50-100x per iteration, and upstream's own float32 result differs
# from its float64 result by ~1e-2 after 4 iterations (measured; the JSON records it). Scaling the LayerNorm gain
# of those sin/cos channels (input_norm.weight[:latent_dim]) makes the problem well-posed enough for a 1e-4 check.
FLOW_EMBEDDING_SCALE = 1e-2

INIT_NOTE = ("the track head is re-initialised with make_goldens.reinit_params(model.track_head, track_seed); then, "
             "with a second generator seeded track_seed + 1, every nn.MultiheadAttention in_proj_weight is redrawn "
             "N(0, 1/sqrt(embed_dim)) and in_proj_bias N(0, 0.1) (the generic rule gives them N(0, 1)), and "
             "ffeat_norm (GroupNorm) weight 1 + N(0, 0.1), bias N(0, 0.1); finally "
             f"updateformer.input_norm.weight[:latent_dim] (the flow sin/cos channels) is multiplied by "
             f"{FLOW_EMBEDDING_SCALE} (conditioning; see flow_embedding_scale)")


def import_track(src):
    U = mg.import_upstream(src)
    from streamvggt.heads.track_head import TrackHead
    from streamvggt.heads.track_modules import base_track_predictor, blocks, utils

    U.TrackHead = TrackHead
    U.BaseTrackerPredictor = base_track_predictor.BaseTrackerPredictor
    U.EfficientUpdateFormer = blocks.EfficientUpdateFormer
    U.CorrBlock = blocks.CorrBlock
    U.track_utils = utils
    return U


def updateformer_kwargs(spec):
    t = spec["tracker"]
    return dict(space_depth=t["depth"], time_depth=t["depth"], input_dim=3 * t["latent_dim"] + 4,
                hidden_size=t["hidden_size"], output_dim=t["latent_dim"] + 2, mlp_ratio=4.0, add_space_attn=True,
                **spec["updateformer"])


def build_tracker(torch, U, spec, seed):
    tracker = U.BaseTrackerPredictor(**spec["tracker"])
    tracker.updateformer = U.EfficientUpdateFormer(**updateformer_kwargs(spec))
    reinit_track(torch, U, tracker, seed)
    return tracker.eval()


def reinit_track(torch, U, module, seed, flow_head_scale=1.0):
    mg.reinit_params(torch, U, module, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, torch.nn.MultiheadAttention):
                m.in_proj_weight.copy_(torch.randn(m.in_proj_weight.shape, generator=gen, dtype=torch.float64)
                                       .mul(1.0 / math.sqrt(m.embed_dim)).float())
                m.in_proj_bias.copy_(torch.randn(m.in_proj_bias.shape, generator=gen, dtype=torch.float64)
                                     .mul(0.1).float())
            elif isinstance(m, torch.nn.GroupNorm):
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen, dtype=torch.float64).mul(0.1).add(1).float())
                m.bias.copy_(torch.randn(m.bias.shape, generator=gen, dtype=torch.float64).mul(0.1).float())
            elif isinstance(m, U.EfficientUpdateFormer):
                m.input_norm.weight[: (m.input_norm.weight.shape[0] - 4) // 3] *= FLOW_EMBEDDING_SCALE
                m.flow_head.weight *= flow_head_scale
                m.flow_head.bias *= flow_head_scale


def build_model(torch, U, spec):
    """tiny_conv / tiny_dino exactly as make_goldens builds them, plus a small TrackHead."""
    model = mg.build_model(torch, U, mg.CONFIGS[spec["base"]])
    dim_in = 2 * mg.CONFIGS[spec["base"]]["aggregator"]["embed_dim"]
    t = spec["tracker"]
    head = U.TrackHead(dim_in=dim_in, patch_size=14, features=t["latent_dim"], iters=spec["iters"],
                       predict_conf=True, stride=t["stride"], corr_levels=t["corr_levels"],
                       corr_radius=t["corr_radius"], hidden_size=t["hidden_size"])
    # TrackHead fixes the DPT's out_channels / layers and the tracker's depth / heads / virtual tracks: swap in
    # small ones built by the same upstream classes with the same fixed arguments.
    head.feature_extractor = U.DPTHead(dim_in=dim_in, patch_size=14, feature_only=True, down_ratio=2,
                                       pos_embed=False, **spec["feature_extractor"])
    head.tracker = U.BaseTrackerPredictor(**t)
    head.tracker.updateformer = U.EfficientUpdateFormer(**updateformer_kwargs(spec))
    reinit_track(torch, U, head, spec["track_seed"], spec.get("flow_head_scale", 1.0))
    model.track_head = head.eval()
    return model


def make_images_u8(torch, seed, B, S, H, W):
    """make_goldens' smooth random images quantised to k/255 (stored as uint8; the model sees k/255 float32)."""
    img = mg.make_images(torch, seed, B, S, H, W)
    u8 = torch.round(img * 255).to(torch.uint8)
    return u8, u8.to(torch.float32) / 255.0


def make_queries(torch, seed, B, N, H, W):
    """Query pixels (x, y) in frame 0: random inside, plus fixed ones on the border and just outside."""
    gen = torch.Generator().manual_seed(seed)
    q = torch.rand((B, N, 2), generator=gen, dtype=torch.float32) * torch.tensor([W - 1.0, H - 1.0])
    q[:, 0] = torch.tensor([0.0, 0.0])
    q[:, 1] = torch.tensor([W - 1.0, H - 1.0])
    q[:, 2] = torch.tensor([-1.5, H / 2.0 + 0.25])
    return q


def run(torch, U, name, spec, out_dir):
    model = build_model(torch, U, spec)
    B, S, H, W = spec["batch"], spec["frames"], spec["height"], spec["width"]
    u8, images = make_images_u8(torch, spec["image_seed"], B, S, H, W)
    queries = make_queries(torch, spec["query_seed"], B, spec["num_queries"], H, W)
    arrs = {"images_u8": u8.numpy(), "query_points": mg.to_np(queries)}
    for k, v in model.track_head.state_dict().items():
        arrs["sd/track_head." + k] = mg.to_np(v)

    # Clip forward with hooks on the track head's two parts (feature maps, every iteration's tracks).
    seen = {}
    h1 = model.track_head.feature_extractor.register_forward_hook(lambda m, i, o: seen.setdefault("fmaps", o))
    h2 = model.track_head.tracker.register_forward_hook(lambda m, i, o: seen.setdefault("tracker", o))
    out = model.forward([{"img": images[:, s].clone()} for s in range(S)], query_points=queries)
    h1.remove()
    h2.remove()
    ress = out.ress
    arrs["clip/track"] = mg.to_np(torch.stack([r["track"] for r in ress], 1))         # [B,S,N,2]
    arrs["clip/track_vis"] = mg.to_np(torch.stack([r["vis"] for r in ress], 1))       # [B,S,N]
    arrs["clip/track_conf"] = mg.to_np(torch.stack([r["track_conf"] for r in ress], 1))
    arrs["clip/track_iterations"] = mg.to_np(torch.stack(seen["tracker"][0], 0))       # [iters,B,S,N,2]
    fm = seen["fmaps"]
    arrs["clip/fmap_frame0_stats"] = mg.to_np(torch.stack([fm[:, 0].mean(), fm[:, 0].std(), fm[:, 0].abs().max()]))

    # Streaming inference of sequence 0 (upstream inference is B = 1).
    frames = [{"img": images[:1, s].clone()} for s in range(S)]
    sres = model.inference(frames, query_points=queries[:1].clone()).ress
    arrs["stream/track"] = mg.to_np(torch.cat([r["track"] for r in sres], 0))          # [S,N,2]
    arrs["stream/track_vis"] = mg.to_np(torch.cat([r["vis"] for r in sres], 0))        # [S,N]
    arrs["stream/track_conf"] = mg.to_np(torch.cat([r["track_conf"] for r in sres], 0))
    # Conditioning: the same call in float64 (max|f32 - f64| / max|f64|), upstream against itself.
    m64 = copy.deepcopy(model).double()
    out64 = m64.forward([{"img": images[:, s].double()} for s in range(S)], query_points=queries.double()).ress
    f64 = {"track": "track", "track_vis": "vis", "track_conf": "track_conf"}
    self_err = {k: float(np.abs(arrs[f"clip/{k}"] - torch.stack([r[v] for r in out64], 1).numpy()).max()
                         / np.abs(torch.stack([r[v] for r in out64], 1).numpy()).max()) for k, v in f64.items()}
    pinned = float(np.abs(arrs["stream/track"] - arrs["query_points"][:1]).max())
    moved = float(np.abs(arrs["clip/track"][0] - arrs["query_points"][0][None]).max())
    for k, v in arrs.items():
        assert np.all(np.isfinite(v.astype(np.float64))), k
    np.savez_compressed(os.path.join(out_dir, name + ".npz"), **arrs)

    meta = {
        "name": name,
        "upstream": {"repo": mg.UPSTREAM_REPO, "commit": mg.UPSTREAM_COMMIT},
        "torch_version": torch.__version__, "numpy_version": np.__version__,
        "base_model": {"config": spec["base"], "weights": f"../{spec['base']}.npz (sd/*)",
                       "kwargs": {k: mg.CONFIGS[spec["base"]][k] for k in ("aggregator", "dino", "camera_head",
                                                                           "dpt_common")}},
        "track_head": {
            "assembly": ("head = TrackHead(dim_in, patch_size=14, features=latent_dim, iters, predict_conf=True, stride, "
                         "corr_levels, corr_radius, hidden_size); head.feature_extractor = DPTHead(dim_in, "
                         "patch_size=14, feature_only=True, down_ratio=2, pos_embed=False, **feature_extractor); "
                         "head.tracker = BaseTrackerPredictor(**tracker); head.tracker.updateformer = "
                         "EfficientUpdateFormer(**updateformer); model.track_head = head"),
            "dim_in": 2 * mg.CONFIGS[spec["base"]]["aggregator"]["embed_dim"], "iters": spec["iters"],
            "feature_extractor": spec["feature_extractor"], "tracker": spec["tracker"],
            "updateformer": updateformer_kwargs(spec),
            "seed": spec["track_seed"], "init": INIT_NOTE, "num_params": int(sum(
                v.numel() for v in model.track_head.state_dict().values())),
        },
        "images": {"shape": [B, S, 3, H, W], "stored": "images_u8 (uint8); the model input is images_u8 / 255 "
                   "(float32)", "seed": spec["image_seed"], "generation": "make_goldens.make_images, rounded to k/255"},
        "query_points": {"shape": [B, spec["num_queries"], 2], "seed": spec["query_seed"],
                         "note": "pixel (x, y) of frame 0; rows 0-2 fixed: (0, 0), (W-1, H-1), (-1.5, H/2+0.25)"},
        "clip": "model.forward(views, query_points=query_points); track/vis/track_conf stacked over frames",
        "stream": "model.inference(frames of sequence 0, query_points=query_points[:1]); stacked over frames",
        "flow_embedding_scale": FLOW_EMBEDDING_SCALE,
        "upstream_f32_vs_f64_rel_err": self_err,
        "stream_track_minus_query_max_abs": pinned,
        "clip_track_minus_query_max_abs": moved,
        "arrays": {k: list(v.shape) for k, v in arrs.items() if not k.startswith("sd/")},
    }
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")
    return arrs, meta


def make_ops(torch, U, out_dir, seed):
    gen = torch.Generator().manual_seed(seed)
    rn = lambda *shape: torch.randn(shape, generator=gen, dtype=torch.float32)  # noqa: E731
    ut = U.track_utils
    ops, meta = {}, {}

    def points(B, shape, H, W):
        # inside, on the border, and up to 2 px outside
        p = torch.rand((B, *shape, 2), generator=gen) * torch.tensor([W + 3.0, H + 3.0]) - 2.0
        p.view(B, -1, 2)[:, 0] = torch.tensor([W - 1.0, H - 1.0])
        p.view(B, -1, 2)[:, 1] = torch.tensor([0.0, 0.0])
        return p

    for hw in [(5, 7), (1, 6), (1, 1)]:
        x = rn(2, 3, *hw)
        c = points(2, (4, 5), *hw)
        key = f"bilinear_{hw[0]}x{hw[1]}"
        ops[f"{key}/input"], ops[f"{key}/coords"] = x, c
        for pad in ("zeros", "border"):
            ops[f"{key}/out_{pad}"] = ut.bilinear_sampler(x, c, align_corners=True, padding_mode=pad)
    meta["bilinear"] = ("bilinear_sampler(input [2,3,H,W], coords [2,4,5,2] pixel (x,y), align_corners=True, "
                        "padding_mode=zeros|border) for H,W in 5x7, 1x6, 1x1 -> [2,3,4,5]")
    x = rn(2, 4, 6, 9)
    c = points(2, (7,), 6, 9)
    ops["sample4d/input"], ops["sample4d/coords"] = x, c
    ops["sample4d/out"] = ut.sample_features4d(x, c)
    meta["sample4d"] = "sample_features4d(input [2,4,6,9], coords [2,7,2]) -> [2,7,4] (border padding)"

    fm = rn(1, 2, 6, 9, 12)
    targets, coords = rn(1, 2, 5, 6), points(1, (2, 5), 9, 12)
    corr = U.CorrBlock(fm, num_levels=4, radius=2)
    ops["corr/fmaps"], ops["corr/targets"], ops["corr/coords"] = fm, targets, coords
    ops["corr/out"] = corr.corr_sample(targets, coords)
    meta["corr"] = ("CorrBlock(fmaps [1,2,6,9,12], num_levels=4, radius=2) (levels 9x12, 4x6, 2x3, 1x1).corr_sample("
                    "targets [1,2,5,6], coords [1,2,5,2]) -> [1,2,5,100]")

    flows = rn(3, 4, 2) * 5
    ops["emb2d/xy"], ops["emb2d/out"] = flows, ut.get_2d_embedding(flows, 16, cat_coords=False)
    ops["sincos/out"] = ut.get_2d_sincos_pos_embed(28, grid_size=(5, 7))
    meta["emb"] = ("get_2d_embedding(xy [3,4,2], 16, cat_coords=False) -> [3,4,32]; "
                   "get_2d_sincos_pos_embed(28, grid_size=(5,7)) -> [1,28,5,7]")

    spec = dict(tracker=dict(stride=2, corr_levels=3, corr_radius=2, latent_dim=8, hidden_size=16,
                             use_spaceatt=True, depth=2, max_scale=518, predict_conf=True),
                updateformer=dict(num_heads=2, num_virtual_tracks=4))
    tracker = build_tracker(torch, U, spec, seed + 10)
    fmaps, q = rn(1, 3, 8, 12, 16), points(1, (5,), 24, 32)
    coord_preds, vis, conf = tracker(query_points=q, fmaps=fmaps, iters=3)
    ops["tracker/fmaps"], ops["tracker/query_points"] = fmaps, q
    ops["tracker/coords"], ops["tracker/vis"], ops["tracker/conf"] = torch.stack(coord_preds, 0), vis, conf
    for k, v in tracker.state_dict().items():
        ops["tracker/sd/" + k] = v
    meta["tracker"] = dict(kwargs=spec["tracker"], updateformer=updateformer_kwargs(spec), iters=3,
                           seed=seed + 10, init=INIT_NOTE,
                           call="tracker(query_points [1,5,2], fmaps [1,3,8,12,16] (B,S,C,H,W), iters=3)")
    ops = {k: mg.to_np(v) for k, v in ops.items()}
    np.savez_compressed(os.path.join(out_dir, "track_ops.npz"), **ops)
    with open(os.path.join(out_dir, "track_ops.json"), "w") as f:
        json.dump({"upstream": {"repo": mg.UPSTREAM_REPO, "commit": mg.UPSTREAM_COMMIT},
                   "torch_version": torch.__version__, "seed": seed, "ops": meta,
                   "arrays": {k: list(v.shape) for k, v in ops.items()}}, f, indent=1)
        f.write("\n")
    return ops


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--upstream-src", required=True, help="path to StreamVGGT/src (contains streamvggt/)")
    ap.add_argument("--out", required=True, help="output directory")
    args = ap.parse_args()
    U = import_track(args.upstream_src)
    import torch

    torch.set_num_threads(1)
    torch.set_grad_enabled(False)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(0)  # constructors draw from the global RNG; every value is overwritten
    os.makedirs(args.out, exist_ok=True)
    digest = hashlib.sha256()
    for name, spec in CONFIGS.items():
        arrs, meta = run(torch, U, name, spec, args.out)
        print(f"== {name}: track head {meta['track_head']['num_params']} params; stream track - query "
              f"{meta['stream_track_minus_query_max_abs']:.3g}, clip track - query {meta['clip_track_minus_query_max_abs']:.3g}; "
              f"upstream f32 vs f64 {meta['upstream_f32_vs_f64_rel_err']}")
        for k in sorted(arrs):
            digest.update(k.encode() + np.ascontiguousarray(arrs[k]).tobytes())
    ops = make_ops(torch, U, args.out, seed=7000)
    for k in sorted(ops):
        digest.update(k.encode() + np.ascontiguousarray(ops[k]).tobytes())
    print("sha256 over all arrays:", digest.hexdigest())


if __name__ == "__main__":
    main()
