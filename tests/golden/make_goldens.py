#!/usr/bin/env python
"""Generate golden vectors for the JAX port by running the UPSTREAM StreamVGGT torch code.

Usage:
    python tests/golden/make_goldens.py --upstream-src /path/to/StreamVGGT/src --out tests/golden

This file contains no upstream code: it only imports upstream modules from the path given by
--upstream-src, builds small instances of them, re-initialises their parameters with a seeded
scheme, calls them, and saves inputs/outputs as float32 arrays (np.savez_compressed) plus a JSON
description of every constructor argument used.

Files written (see README.md next to this script):
    tiny_conv.npz / .json      conv patch embed, B=1, S=5, 42x56, clip forward + streaming inference
    tiny_dino.npz / .json      tiny DINOv2 patch embed, B=1, S=4, 56x84, clip forward + streaming inference
    tiny_conv_b2.npz / .json   same weights as tiny_conv (not stored again), B=2, S=3, clip forward only
    ops.npz                    per-op goldens (RoPE, DINO pos-embed interpolation, DPT pieces, pose
                               encoding, rotations, one Attention module)
"""

import argparse
import functools
import hashlib
import json
import math
import os
import sys
import types

import numpy as np

UPSTREAM_REPO = "wzzheng/StreamVGGT"
UPSTREAM_COMMIT = "3e28c5c"


# --------------------------------------------------------------------------------------------
# Import machinery
# --------------------------------------------------------------------------------------------

def install_stubs():
    """Stub out transformers.file_utils.ModelOutput and huggingface_hub.PyTorchModelHubMixin.

    streamvggt.models.streamvggt imports both only for a dataclass base class and a mixin.
    """
    if "transformers.file_utils" not in sys.modules:
        transformers = types.ModuleType("transformers")
        file_utils = types.ModuleType("transformers.file_utils")

        class ModelOutput(dict):
            """Minimal dict-like stand-in for transformers' ModelOutput."""

            def __post_init__(self):
                for k, v in self.__dict__.items():
                    if v is not None:
                        self[k] = v

        file_utils.ModelOutput = ModelOutput
        transformers.file_utils = file_utils
        sys.modules["transformers"] = transformers
        sys.modules["transformers.file_utils"] = file_utils
    if "huggingface_hub" not in sys.modules:
        hub = types.ModuleType("huggingface_hub")

        class PyTorchModelHubMixin:
            pass

        hub.PyTorchModelHubMixin = PyTorchModelHubMixin
        sys.modules["huggingface_hub"] = hub


def import_upstream(src):
    sys.path.insert(0, os.path.abspath(src))
    install_stubs()
    import torch  # noqa: F401
    from streamvggt.models.streamvggt import StreamVGGT
    from streamvggt.models.aggregator import Aggregator
    from streamvggt.heads.camera_head import CameraHead
    from streamvggt.heads import dpt_head
    from streamvggt.heads import utils as head_utils
    from streamvggt.layers.vision_transformer import DinoVisionTransformer
    from streamvggt.layers.block import NestedTensorBlock
    from streamvggt.layers.attention import Attention, MemEffAttention
    from streamvggt.layers.layer_scale import LayerScale
    from streamvggt.layers.rope import RotaryPositionEmbedding2D, PositionGetter
    from streamvggt.utils import pose_enc, rotation

    return types.SimpleNamespace(
        StreamVGGT=StreamVGGT,
        Aggregator=Aggregator,
        CameraHead=CameraHead,
        DPTHead=dpt_head.DPTHead,
        dpt_head=dpt_head,
        head_utils=head_utils,
        DinoVisionTransformer=DinoVisionTransformer,
        NestedTensorBlock=NestedTensorBlock,
        Attention=Attention,
        MemEffAttention=MemEffAttention,
        LayerScale=LayerScale,
        RotaryPositionEmbedding2D=RotaryPositionEmbedding2D,
        PositionGetter=PositionGetter,
        pose_enc=pose_enc,
        rotation=rotation,
    )


# --------------------------------------------------------------------------------------------
# Configurations
# --------------------------------------------------------------------------------------------

CONFIGS = {
    "tiny_conv": dict(
        seed=1000,
        aggregator=dict(
            img_size=518, patch_size=14, embed_dim=32, depth=4, num_heads=2, mlp_ratio=4.0,
            num_register_tokens=4, patch_embed="conv", rope_freq=100,
        ),
        dino=None,
        camera_head=dict(dim_in=64, trunk_depth=2, num_heads=2, mlp_ratio=4),
        dpt_common=dict(dim_in=64, patch_size=14, features=16, out_channels=[8, 16, 32, 32],
                        intermediate_layer_idx=[0, 1, 2, 3]),
        batch=1, frames=5, height=42, width=56,
        stream=True,
        # multiplier applied to scratch.output_conv2.2.{weight,bias} after re-initialisation
        final_conv_scale=dict(depth_head=1.0, point_head=1.0),
        # added to camera_head.pose_branch.fc2.bias[7:9] (FoV channels) after re-initialisation, so that the
        # relu'd FoV is not all zero (applied once per refinement iteration, so it accumulates 4x)
        fov_bias_offset=1.0,
    ),
    "tiny_dino": dict(
        seed=2000,
        aggregator=dict(
            img_size=70, patch_size=14, embed_dim=48, depth=3, num_heads=2, mlp_ratio=4.0,
            num_register_tokens=4, patch_embed="conv", rope_freq=100,
        ),
        # replaces aggregator.patch_embed
        dino=dict(
            img_size=70, patch_size=14, embed_dim=48, depth=2, num_heads=2, mlp_ratio=4,
            num_register_tokens=4, interpolate_antialias=True, interpolate_offset=0.0,
            block_chunks=0, init_values=1.0,
        ),
        camera_head=dict(dim_in=96, trunk_depth=2, num_heads=2, mlp_ratio=4),
        dpt_common=dict(dim_in=96, patch_size=14, features=16, out_channels=[8, 16, 24, 24],
                        intermediate_layer_idx=[0, 1, 1, 2]),
        batch=1, frames=4, height=56, width=84,
        stream=True,
        final_conv_scale=dict(depth_head=2.0, point_head=2.0),
        fov_bias_offset=0.6,
    ),
    "tiny_conv_b2": dict(
        seed=3000,
        weights_from="tiny_conv",
        batch=2, frames=3, height=42, width=56,
        stream=False,
    ),
}

DEPTH_HEAD_KW = dict(output_dim=2, activation="exp", conf_activation="expp1")
POINT_HEAD_KW = dict(output_dim=4, activation="inv_log", conf_activation="expp1")
DINO_BLOCK_FN_DESC = "functools.partial(streamvggt.layers.block.NestedTensorBlock, attn_class=streamvggt.layers.attention.MemEffAttention)"


# --------------------------------------------------------------------------------------------
# Seeded re-initialisation
# --------------------------------------------------------------------------------------------

INIT_DESCRIPTION = {
    "Linear.weight": "N(0, std=1/sqrt(in_features))",
    "Conv2d.weight": "N(0, std=1/sqrt(in_channels/groups*kh*kw))",
    "ConvTranspose2d.weight": "N(0, std=1/sqrt(in_channels*kh*kw/(sh*sw)))  (= 1/sqrt(in_channels) when stride==kernel)",
    "Linear/Conv/ConvTranspose bias": "N(0, std=0.1)",
    "LayerNorm.weight": "1 + N(0, std=0.1)",
    "LayerNorm.bias": "N(0, std=0.1)",
    "LayerScale.gamma": "U(0.3, 1.0)",
    "other parameters (camera_token, register_token, DINO cls_token/pos_embed/register_tokens/mask_token, camera_head.empty_pose_tokens)": "N(0, 1)",
    "order": "modules visited in model.named_modules() order, parameters in module order, one torch.Generator seeded with the config seed; then the remaining (non-module-owned) parameters in named_parameters() order",
    "final_conv_scale": "after the above, {depth,point}_head.scratch.output_conv2.2.weight and .bias are multiplied by final_conv_scale[head]",
    "fov_bias_offset": "then fov_bias_offset is added to camera_head.pose_branch.fc2.bias[7:9] (the two FoV channels)",
}


def reinit_params(torch, U, model, seed):
    nn = torch.nn
    gen = torch.Generator().manual_seed(seed)
    done = set()

    def normal_(p, mean, std):
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64).mul(std).add(mean).to(p.dtype))
        done.add(id(p))

    def uniform_(p, lo, hi):
        with torch.no_grad():
            p.copy_((torch.rand(p.shape, generator=gen, dtype=torch.float64) * (hi - lo) + lo).to(p.dtype))
        done.add(id(p))

    for name, m in model.named_modules():
        if isinstance(m, nn.Linear):
            normal_(m.weight, 0.0, 1.0 / math.sqrt(m.in_features))
            if m.bias is not None:
                normal_(m.bias, 0.0, 0.1)
        elif isinstance(m, nn.ConvTranspose2d):
            kh, kw = m.kernel_size
            sh, sw = m.stride
            fan_in = m.in_channels * kh * kw / (sh * sw)
            normal_(m.weight, 0.0, 1.0 / math.sqrt(fan_in))
            if m.bias is not None:
                normal_(m.bias, 0.0, 0.1)
        elif isinstance(m, nn.Conv2d):
            kh, kw = m.kernel_size
            fan_in = m.in_channels // m.groups * kh * kw
            normal_(m.weight, 0.0, 1.0 / math.sqrt(fan_in))
            if m.bias is not None:
                normal_(m.bias, 0.0, 0.1)
        elif isinstance(m, nn.LayerNorm):
            if m.weight is not None:
                normal_(m.weight, 1.0, 0.1)
            if m.bias is not None:
                normal_(m.bias, 0.0, 0.1)
        elif isinstance(m, U.LayerScale):
            uniform_(m.gamma, 0.3, 1.0)
        else:
            for pn, p in m.named_parameters(recurse=False):
                if id(p) not in done:
                    normal_(p, 0.0, 1.0)
    for pn, p in model.named_parameters():
        if id(p) not in done:
            normal_(p, 0.0, 1.0)
    missing = [n for n, p in model.named_parameters() if id(p) not in done]
    assert not missing, missing


# --------------------------------------------------------------------------------------------
# Model assembly
# --------------------------------------------------------------------------------------------

def dpt_kwargs(cfg, head):
    kw = dict(cfg["dpt_common"])
    kw.update(DEPTH_HEAD_KW if head == "depth_head" else POINT_HEAD_KW)
    return kw


def build_model(torch, U, cfg):
    model = U.StreamVGGT.__new__(U.StreamVGGT)
    torch.nn.Module.__init__(model)
    agg = U.Aggregator(**cfg["aggregator"])
    if cfg["dino"] is not None:
        dino = U.DinoVisionTransformer(
            block_fn=functools.partial(U.NestedTensorBlock, attn_class=U.MemEffAttention), **cfg["dino"]
        )
        agg.patch_embed = dino
    model.aggregator = agg
    model.camera_head = U.CameraHead(**cfg["camera_head"])
    model.point_head = U.DPTHead(**dpt_kwargs(cfg, "point_head"))
    model.depth_head = U.DPTHead(**dpt_kwargs(cfg, "depth_head"))
    model.track_head = None
    model.eval()
    reinit_params(torch, U, model, cfg["seed"])
    with torch.no_grad():
        for head, s in cfg["final_conv_scale"].items():
            conv = getattr(model, head).scratch.output_conv2[2]
            conv.weight.mul_(s)
            conv.bias.mul_(s)
        model.camera_head.pose_branch.fc2.bias[7:9] += cfg["fov_bias_offset"]
    return model


def make_images(torch, seed, B, S, H, W):
    """Smooth-ish random images in [0,1]: low-res uniform noise, bilinearly upsampled, plus small noise."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.rand((B * S, 3, max(2, H // 7), max(2, W // 7)), generator=gen, dtype=torch.float32)
    up = torch.nn.functional.interpolate(lo, size=(H, W), mode="bilinear", align_corners=False)
    noise = (torch.rand((B * S, 3, H, W), generator=gen, dtype=torch.float32) - 0.5) * 0.1
    img = (up + noise).clamp(0.0, 1.0)
    return img.reshape(B, S, 3, H, W).contiguous()


# --------------------------------------------------------------------------------------------
# Running the model with hooks
# --------------------------------------------------------------------------------------------

def to_np(t):
    return t.detach().to("cpu").float().contiguous().numpy()  # float() first: numpy has no bf16 (autocast runs)


class Recorder:
    """Forward hooks that clone what the aggregator, its patch embed and the camera head return."""

    def __init__(self, model):
        self.agg, self.patch, self.cam = [], [], []
        self.handles = [
            model.aggregator.register_forward_hook(self._agg_hook),
            model.aggregator.patch_embed.register_forward_hook(self._patch_hook),
            model.camera_head.register_forward_hook(self._cam_hook),
        ]

    def _agg_hook(self, mod, inp, out):
        self.agg.append([t.detach().clone() for t in out[0]])

    def _patch_hook(self, mod, inp, out):
        if isinstance(out, dict):
            out = out["x_norm_patchtokens"]
        self.patch.append(out.detach().clone())

    def _cam_hook(self, mod, inp, out):
        lst = out[0] if isinstance(out, tuple) else out
        self.cam.append([t.detach().clone() for t in lst])

    def remove(self):
        for h in self.handles:
            h.remove()


def run_clip(torch, model, images):
    B, S = images.shape[:2]
    rec = Recorder(model)
    views = [{"img": images[:, s].clone()} for s in range(S)]
    out = model.forward(views)
    rec.remove()
    assert len(rec.agg) == 1 and len(rec.cam) == 1 and len(rec.patch) == 1
    ress = out.ress
    res = {}
    stack = lambda key: torch.stack([r[key] for r in ress], dim=1)  # noqa: E731
    res["clip/depth"] = stack("depth")                      # [B,S,H,W,1]
    res["clip/depth_conf"] = stack("depth_conf")            # [B,S,H,W]
    res["clip/world_points"] = stack("pts3d_in_other_view")  # [B,S,H,W,3]
    res["clip/world_points_conf"] = stack("conf")           # [B,S,H,W]
    res["clip/pose_enc"] = stack("camera_pose")             # [B,S,9]
    res["clip/pose_enc_iters"] = torch.stack(rec.cam[0], dim=0)  # [iters,B,S,9]
    assert torch.equal(res["clip/pose_enc_iters"][-1], res["clip/pose_enc"])
    for l, t in enumerate(rec.agg[0]):
        res[f"clip/agg/{l}"] = t                            # [B,S,P,2C]
    pt = rec.patch[0]
    res["clip/patch_tokens"] = pt.reshape(B, S, *pt.shape[1:])  # [B,S,h*w,C]
    return {k: to_np(v) for k, v in res.items()}, sorted(ress[0].keys())


def run_stream(torch, model, images):
    B, S = images.shape[:2]
    assert B == 1
    rec = Recorder(model)
    frames = [{"img": images[:, s].clone()} for s in range(S)]
    out = model.inference(frames)
    rec.remove()
    assert len(rec.agg) == S and len(rec.cam) == S and len(rec.patch) == S
    ress = out.ress
    res = {}
    cat = lambda key: torch.cat([r[key] for r in ress], dim=0)  # noqa: E731
    res["stream/depth"] = cat("depth")                      # [S,H,W,1]
    res["stream/depth_conf"] = cat("depth_conf")            # [S,H,W]
    res["stream/world_points"] = cat("pts3d_in_other_view")  # [S,H,W,3]
    res["stream/world_points_conf"] = cat("conf")           # [S,H,W]
    res["stream/pose_enc"] = cat("camera_pose")             # [S,9]
    # per frame: list of iters x [1,1,9] -> [iters,S,9]
    res["stream/pose_enc_iters"] = torch.stack(
        [torch.cat([rec.cam[s][it][:, 0] for s in range(S)], dim=0) for it in range(len(rec.cam[0]))], dim=0
    )
    assert torch.equal(res["stream/pose_enc_iters"][-1], res["stream/pose_enc"])
    L = len(rec.agg[0])
    for l in range(L):
        res[f"stream/agg/{l}"] = torch.cat([rec.agg[s][l][0] for s in range(S)], dim=0)  # [S,P,2C]
    res["stream/patch_tokens"] = torch.cat(rec.patch, dim=0)  # [S,h*w,C]
    return {k: to_np(v) for k, v in res.items()}, sorted(ress[0].keys())


def summarize(arrs):
    out = {}
    for k, v in arrs.items():
        if k.startswith("sd/"):
            continue
        out[k] = dict(shape=list(v.shape), min=float(v.min()), max=float(v.max()),
                      max_abs=float(np.abs(v).max()), mean_abs=float(np.abs(v).mean()))
    return out


def run_config(torch, U, name, cfg, out_dir, models):
    base = CONFIGS[cfg["weights_from"]] if "weights_from" in cfg else cfg
    if "weights_from" in cfg:
        model = models[cfg["weights_from"]]
    else:
        model = build_model(torch, U, cfg)
        models[name] = model
    B, S, H, W = cfg["batch"], cfg["frames"], cfg["height"], cfg["width"]
    images = make_images(torch, cfg["seed"] + 1, B, S, H, W)

    arrs = {}
    if "weights_from" not in cfg:
        for k, v in model.state_dict().items():
            arrs["sd/" + k] = to_np(v)
    arrs["images"] = to_np(images)
    clip, res_keys = run_clip(torch, model, images)
    arrs.update(clip)
    cmp = None
    if cfg["stream"]:
        stream, _ = run_stream(torch, model, images)
        arrs.update(stream)
        cmp = {}
        for k in ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "patch_tokens"]:
            cmp[k] = float(np.abs(arrs["stream/" + k] - arrs["clip/" + k][0]).max())
        L = base["aggregator"]["depth"]
        cmp["agg_max_over_layers"] = float(max(np.abs(arrs[f"stream/agg/{l}"] - arrs[f"clip/agg/{l}"][0]).max()
                                               for l in range(L)))
        cmp["pose_enc_iters"] = [float(np.abs(arrs["stream/pose_enc_iters"][i] - arrs["clip/pose_enc_iters"][i, 0]).max())
                                 for i in range(arrs["clip/pose_enc_iters"].shape[0])]

    for k, v in arrs.items():
        assert v.dtype == np.float32, k
        assert np.all(np.isfinite(v)), k

    np.savez_compressed(os.path.join(out_dir, name + ".npz"), **arrs)

    sd = model.state_dict()
    h = base["aggregator"]["img_size"]  # noqa: F841
    pgrid = (H // base["aggregator"]["patch_size"], W // base["aggregator"]["patch_size"])
    meta = {
        "name": name,
        "upstream": {"repo": UPSTREAM_REPO, "commit": UPSTREAM_COMMIT},
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "seed": base["seed"],
        "image_seed": cfg["seed"] + 1,
        "weights": {
            "file": (cfg.get("weights_from", name)) + ".npz",
            "prefix": "sd/",
            "shared_with": cfg.get("weights_from"),
            "num_keys": len(sd),
            "num_params": int(sum(v.numel() for v in sd.values())),
            "init": INIT_DESCRIPTION,
            "final_conv_scale": base["final_conv_scale"],
            "fov_bias_offset": base["fov_bias_offset"],
        },
        "assembly": ("model = StreamVGGT.__new__(StreamVGGT); nn.Module.__init__(model); "
                     "model.aggregator = Aggregator(**aggregator)"
                     + ("; model.aggregator.patch_embed = DinoVisionTransformer(block_fn=" + DINO_BLOCK_FN_DESC + ", **dino)"
                        if base["dino"] is not None else "")
                     + "; model.camera_head = CameraHead(**camera_head); model.point_head = DPTHead(**point_head); "
                     "model.depth_head = DPTHead(**depth_head); model.track_head = None; model.eval()"),
        "aggregator": base["aggregator"],
        "dino": (dict(base["dino"], block_fn=DINO_BLOCK_FN_DESC) if base["dino"] is not None else None),
        "camera_head": base["camera_head"],
        "depth_head": dpt_kwargs(base, "depth_head"),
        "point_head": dpt_kwargs(base, "point_head"),
        "track_head": None,
        "images": {"shape": [B, S, 3, H, W], "layout": "B,S,3,H,W", "range": [0.0, 1.0],
                   "generation": "uniform [0,1] at (H//7, W//7), bilinear upsample (align_corners=False), + U(-0.05,0.05), clamp [0,1]"},
        "patch_grid_hw": list(pgrid),
        "tokens_per_frame": 1 + base["aggregator"]["num_register_tokens"] + pgrid[0] * pgrid[1],
        "patch_start_idx": 1 + base["aggregator"]["num_register_tokens"],
        "camera_num_iterations": 4,
        "clip": {"call": "model.forward([{'img': images[:, s]} for s in range(S)])",
                 "per_frame_output_keys": res_keys},
        "stream": ({"call": "model.inference([{'img': images[:, s]} for s in range(S)])  (B=1)"} if cfg["stream"] else None),
        "stream_vs_clip_max_abs_diff": cmp,
        "arrays": summarize(arrs),
        "state_dict_shapes": {k: list(v.shape) for k, v in sd.items()} if "weights_from" not in cfg else None,
        "runtime": {"threads": torch.get_num_threads(), "deterministic_algorithms": True, "dtype": "float32",
                    "grad_enabled": False},
    }
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
        json.dump(meta, f, indent=1, sort_keys=False)
        f.write("\n")
    return arrs, meta


# --------------------------------------------------------------------------------------------
# Per-op goldens
# --------------------------------------------------------------------------------------------

def aggregator_positions(torch, U, B, h, w, n_special=5):
    pos = U.PositionGetter()(B, h, w, device=torch.device("cpu")) + 1
    special = torch.zeros(B, n_special, 2, dtype=pos.dtype)
    return torch.cat([special, pos], dim=1)


def make_ops(torch, U, out_dir, seed, tiny_dino_dino):
    gen = torch.Generator().manual_seed(seed)
    rn = lambda *shape: torch.randn(shape, generator=gen, dtype=torch.float32)  # noqa: E731
    ops = {}
    meta = {}

    # (a) RoPE ----------------------------------------------------------------------------------
    rope = U.RotaryPositionEmbedding2D(frequency=100)
    pos = aggregator_positions(torch, U, 1, 3, 4)  # [1,17,2] int64
    x = rn(1, 2, pos.shape[1], 16)
    ops["rope/x"] = x.clone()
    ops["rope/pos"] = pos.to(torch.float32)
    ops["rope/out"] = rope(x, pos)
    meta["rope"] = "RotaryPositionEmbedding2D(frequency=100)(x [1,2,17,16], pos [1,17,2] (y,x)); pos = PositionGetter(1,3,4)+1 with 5 (0,0) rows prepended (stored as float, cast to int)"

    # (b) DINO pos-embed interpolation ----------------------------------------------------------
    tiny_dino_model = tiny_dino_dino  # the DINO inside the tiny_dino model (re-initialised weights)
    Hh, Ww = 56, 84
    n_tok = 1 + (Hh // 14) * (Ww // 14)
    dummy = torch.zeros(1, n_tok, tiny_dino_model.embed_dim)
    ops["pe_tiny/pos_embed"] = tiny_dino_model.pos_embed.detach().clone()
    ops["pe_tiny/out_56x84"] = tiny_dino_model.interpolate_pos_encoding(dummy, Hh, Ww)
    meta["pe_tiny"] = ("the tiny_dino model's DINO (aggregator.patch_embed); pos_embed (1,26,48) [cls + 5x5 grid] "
                       "== sd/aggregator.patch_embed.pos_embed of tiny_dino.npz; "
                       "out_56x84 = interpolate_pos_encoding(x with 1+4*6 tokens, 56, 84) -> (1,25,48)")
    big = U.DinoVisionTransformer(
        img_size=518, patch_size=14, embed_dim=16, depth=1, num_heads=1, mlp_ratio=4,
        block_fn=functools.partial(U.NestedTensorBlock, attn_class=U.MemEffAttention),
        num_register_tokens=4, interpolate_antialias=True, interpolate_offset=0.0, block_chunks=0, init_values=1.0,
    )
    with torch.no_grad():
        big.pos_embed.copy_(rn(*big.pos_embed.shape))
    ops["pe_518/pos_embed"] = big.pos_embed.detach().clone()  # (1,1370,16)
    pe_sizes = [(392, 518), (294, 518), (518, 518), (518, 392), (560, 616), (196, 280)]
    for (hh, ww) in pe_sizes:
        dummy = torch.zeros(1, 1 + (hh // 14) * (ww // 14), 16)
        ops[f"pe_518/out_{hh}x{ww}"] = big.interpolate_pos_encoding(dummy, hh, ww)
    meta["pe_518"] = ("DinoVisionTransformer(img_size=518, patch_size=14, embed_dim=16, depth=1, num_heads=1, "
                      "num_register_tokens=4, interpolate_antialias=True, interpolate_offset=0.0) with pos_embed ~N(0,1); "
                      "out_{H}x{W} = interpolate_pos_encoding(x, H, W) for image H x W (grid H/14 x W/14); "
                      "518x518 is the no-interpolation pass-through")

    # (c) DPT pieces ----------------------------------------------------------------------------
    nn = torch.nn
    F8 = 8
    rcu = U.dpt_head.ResidualConvUnit(F8, nn.ReLU(inplace=True), bn=False)
    reinit_params(torch, U, rcu, seed + 1)
    x = rn(2, F8, 5, 7)
    ops["rcu/x"] = x.clone()
    for k, v in rcu.state_dict().items():
        ops["rcu/sd/" + k] = v.clone()
    ops["rcu/out"] = rcu(x.clone())
    meta["rcu"] = "dpt_head.ResidualConvUnit(8, nn.ReLU(inplace=True), bn=False); out = rcu(x) (x [2,8,5,7]); note upstream's in-place ReLU makes the skip add relu(x)"

    ffb = U.dpt_head._make_fusion_block(F8)
    reinit_params(torch, U, ffb, seed + 2)
    x0 = rn(2, F8, 5, 7)
    x1 = rn(2, F8, 5, 7)
    ops["ffb_res/x0"] = x0.clone()
    ops["ffb_res/x1"] = x1.clone()
    for k, v in ffb.state_dict().items():
        ops["ffb_res/sd/" + k] = v.clone()
    ops["ffb_res/out_size_9x13"] = ffb(x0.clone(), x1.clone(), size=(9, 13))
    ops["ffb_res/out_scale2"] = ffb(x0.clone(), x1.clone())
    meta["ffb_res"] = "dpt_head._make_fusion_block(8) (has_residual=True): out_size_9x13 = ffb(x0, x1, size=(9,13)); out_scale2 = ffb(x0, x1) (scale_factor 2 -> 10x14)"

    ffb4 = U.dpt_head._make_fusion_block(F8, has_residual=False)
    reinit_params(torch, U, ffb4, seed + 3)
    x0 = rn(2, F8, 3, 4)
    ops["ffb_nores/x0"] = x0.clone()
    for k, v in ffb4.state_dict().items():
        ops["ffb_nores/sd/" + k] = v.clone()
    ops["ffb_nores/out_size_5x7"] = ffb4(x0.clone(), size=(5, 7))
    ops["ffb_nores/out_scale2"] = ffb4(x0.clone())
    meta["ffb_nores"] = "dpt_head._make_fusion_block(8, has_residual=False): out_size_5x7 = ffb(x0, size=(5,7)); out_scale2 = ffb(x0) (-> 6x8)"

    grid = U.head_utils.create_uv_grid(6, 4, aspect_ratio=84 / 56, dtype=torch.float32)
    ops["uv/grid_w6_h4"] = grid  # (4,6,2)
    ops["uv/embed_w6_h4_c16"] = U.head_utils.position_grid_to_embed(grid, 16)  # (4,6,16)
    grid2 = U.head_utils.create_uv_grid(84, 56, aspect_ratio=84 / 56, dtype=torch.float32)
    ops["uv/embed_w84_h56_c8"] = U.head_utils.position_grid_to_embed(grid2, 8)  # (56,84,8)
    meta["uv"] = ("grid_w6_h4 = heads.utils.create_uv_grid(6, 4, aspect_ratio=84/56, dtype=float32) -> (4,6,2); "
                  "embed_w6_h4_c16 = position_grid_to_embed(grid_w6_h4, 16); "
                  "embed_w84_h56_c8 = position_grid_to_embed(create_uv_grid(84, 56, aspect_ratio=84/56), 8). "
                  "DPT adds 0.1 * embed (channels last -> permuted to channels first)")

    x = rn(2, 3, 5, 7)
    ops["interp/x"] = x.clone()
    ops["interp/out_14x20"] = U.dpt_head.custom_interpolate(x, (14, 20), mode="bilinear", align_corners=True)
    ops["interp/out_scale2"] = U.dpt_head.custom_interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
    meta["interp"] = "dpt_head.custom_interpolate(x [2,3,5,7], size) bilinear align_corners=True: out_14x20 (size=(14,20)), out_scale2 (scale_factor=2 -> 10x14)"

    # (d) pose encoding and rotations -----------------------------------------------------------
    t = rn(2, 3, 3)
    q = rn(2, 3, 4) * (0.5 + torch.rand((2, 3, 1), generator=gen))  # non-unit quaternions
    fov = 0.5 + torch.rand((2, 3, 2), generator=gen)  # (0.5, 1.5)
    enc = torch.cat([t, q, fov], dim=-1)
    ops["pose/enc"] = enc.clone()
    extr, intr = U.pose_enc.pose_encoding_to_extri_intri(enc, image_size_hw=(56, 84))
    ops["pose/extrinsics"] = extr  # [2,3,3,4]
    ops["pose/intrinsics"] = intr  # [2,3,3,3]
    ops["pose/enc_roundtrip"] = U.pose_enc.extri_intri_to_pose_encoding(extr, intr, image_size_hw=(56, 84))
    meta["pose"] = ("enc [2,3,9] = [t ~N(0,1), q ~N(0,1)*U(0.5,1.5) (xyzw, non-unit), fov_h, fov_w ~U(0.5,1.5)]; "
                    "extrinsics, intrinsics = pose_encoding_to_extri_intri(enc, image_size_hw=(56,84)); "
                    "enc_roundtrip = extri_intri_to_pose_encoding(extrinsics, intrinsics, image_size_hw=(56,84)) "
                    "(quaternion comes back unit-norm with w>=0)")

    # quaternions exercising all four mat_to_quat branches (dominant |i|,|j|,|k|,|r|), plus random ones
    qs = []
    for dom in range(4):
        for sgn in (1.0, -1.0):
            v = rn(4) * 0.3
            v[dom] = sgn * (1.0 + 0.5 * torch.rand((), generator=gen))
            qs.append(v)
    qs.append(rn(8, 4))
    quat = torch.cat([torch.stack(qs[:8]), qs[8]], dim=0)  # [16,4], non-unit
    ops["rot/quat"] = quat.clone()
    mats = U.rotation.quat_to_mat(quat)
    ops["rot/mat"] = mats  # [16,3,3]
    ops["rot/quat_from_mat"] = U.rotation.mat_to_quat(mats)  # [16,4]
    meta["rot"] = ("quat [16,4] xyzw non-unit (rows 0-7: dominant component i,i,j,j,k,k,r,r with sign +,-; rows 8-15 random); "
                   "mat = rotation.quat_to_mat(quat); quat_from_mat = rotation.mat_to_quat(mat)")

    # (e) one Attention module with qk_norm and RoPE --------------------------------------------
    rope2 = U.RotaryPositionEmbedding2D(frequency=100)
    attn = U.Attention(32, num_heads=2, qk_norm=True, rope=rope2)
    reinit_params(torch, U, attn, seed + 4)
    pos = aggregator_positions(torch, U, 2, 3, 4)  # [2,17,2]
    x = rn(2, 17, 32)
    ops["attn/x"] = x.clone()
    ops["attn/pos"] = pos.to(torch.float32)
    for k, v in attn.state_dict().items():
        ops["attn/sd/" + k] = v.clone()
    ops["attn/out"] = attn(x.clone(), pos=pos)
    # two "frames" of 17 tokens with the aggregator's frame-causal mask, and the same via the KV cache
    P = 17
    xf = rn(1, 2 * P, 32)
    posf = aggregator_positions(torch, U, 1, 3, 4).repeat(1, 2, 1)  # [1,34,2]
    fid = torch.arange(2 * P) // P
    mask = (fid.unsqueeze(1) < fid.unsqueeze(0)).to(torch.float32) * torch.finfo(torch.float32).min
    ops["attn/x2"] = xf.clone()
    ops["attn/pos2"] = posf.to(torch.float32)
    ops["attn/out2_masked"] = attn(xf.clone(), pos=posf, attn_mask=mask)
    pos1 = aggregator_positions(torch, U, 1, 3, 4)
    o0, kv = attn(xf[:, :P].clone(), pos=pos1, past_key_values=None, use_cache=True)
    o1, kv = attn(xf[:, P:].clone(), pos=pos1, past_key_values=kv, use_cache=True)
    ops["attn/out2_cached"] = torch.cat([o0, o1], dim=1)
    ops["attn/cache_k"] = kv[0]  # [1,2,2,17,16] raw k (pre-norm, pre-rope)
    ops["attn/cache_v"] = kv[1]
    meta["attn"] = ("layers.attention.Attention(32, num_heads=2, qk_norm=True, rope=RotaryPositionEmbedding2D(100)) "
                    "(qkv_bias, proj_bias True; fused SDPA). out = attn(x [2,17,32], pos [2,17,2]). "
                    "x2 [1,34,32] = two frames of 17 tokens, pos2 = per-frame positions tiled; out2_masked = attn(x2, pos2, "
                    "attn_mask = finfo.min where frame(q) < frame(k)); out2_cached = cat(attn(x2[:, :17], pos, use_cache=True), "
                    "attn(x2[:, 17:], pos, past_key_values=cache, use_cache=True)); cache_k/cache_v = final cache [B,H,frames,17,Dh]")

    ops = {k: to_np(v) for k, v in ops.items()}
    for k, v in ops.items():
        assert np.all(np.isfinite(v)), k
    np.savez_compressed(os.path.join(out_dir, "ops.npz"), **ops)
    return ops, meta


# --------------------------------------------------------------------------------------------

def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--upstream-src", required=True, help="path to StreamVGGT/src (contains streamvggt/)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, for reproducibility)")
    args = ap.parse_args()

    U = import_upstream(args.upstream_src)
    import torch

    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)
    torch.use_deterministic_algorithms(True)
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False
    torch.manual_seed(0)  # constructors draw from the global RNG; all values are overwritten anyway
    torch.set_default_dtype(torch.float32)

    os.makedirs(args.out, exist_ok=True)
    models = {}
    summary = {}
    for name, cfg in CONFIGS.items():
        arrs, meta = run_config(torch, U, name, cfg, args.out, models)
        summary[name] = meta
        print(f"== {name}: {len(arrs)} arrays, {meta['weights']['num_params']} params")
        for k, s in meta["arrays"].items():
            if "/agg/" in k and not k.endswith("/0"):
                continue
            print(f"   {k:32s} shape={s['shape']}  min={s['min']:.4g}  max={s['max']:.4g}  max_abs={s['max_abs']:.4g}")
        if meta["stream_vs_clip_max_abs_diff"] is not None:
            print("   stream vs clip max |diff|:", json.dumps(meta["stream_vs_clip_max_abs_diff"]))

    ops, ops_meta = make_ops(torch, U, args.out, seed=4000, tiny_dino_dino=models["tiny_dino"].aggregator.patch_embed)
    with open(os.path.join(args.out, "ops.json"), "w") as f:
        json.dump({"upstream": {"repo": UPSTREAM_REPO, "commit": UPSTREAM_COMMIT}, "torch_version": torch.__version__,
                   "seed": 4000, "init": INIT_DESCRIPTION, "ops": ops_meta,
                   "arrays": {k: list(v.shape) for k, v in ops.items()}}, f, indent=1)
        f.write("\n")
    print(f"== ops: {len(ops)} arrays")

    # content digest, for checking determinism across runs
    h = hashlib.sha256()
    for name in list(CONFIGS) + ["ops"]:
        with np.load(os.path.join(args.out, name + ".npz")) as z:
            for k in sorted(z.files):
                h.update(k.encode())
                h.update(np.ascontiguousarray(z[k]).tobytes())
    print("content sha256:", h.hexdigest())


if __name__ == "__main__":
    main()
