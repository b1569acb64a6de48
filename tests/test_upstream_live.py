"""Live parity against the upstream torch StreamVGGT (skipped unless STREAMVGGT_SRC points at its src/ folder).

    STREAMVGGT_SRC=/path/to/StreamVGGT/src python -m pytest -m upstream tests/test_upstream_live.py -s

Each config builds an upstream model with seeded random weights (every parameter re-initialised, see
tests/golden/make_goldens.py), converts its state dict with our converter, and compares the clip ``forward``
(batch 2 for the small configs) and the streaming ``inference`` (4 or 5 frames; 3 at full width; our default
camera mode) on max|jax - torch| / max|torch| <= 1e-4 per output (depth, confidences, world points, pose encoding,
extrinsic / intrinsic against upstream's pose_encoding_to_extri_intri of upstream's pose encoding, and every
aggregator layer), float32 with matmul precision "highest" (conftest).
The full-width config is DINOv2-L / embed 1024 / DPT 256 [256, 512, 1024, 1024] at 518 wide x 392 high, with
reduced depths; it exercises the 37x37 -> 28x37 pos-embed interpolation. With ``-s`` the module prints the
measured errors; with PARITY_REPORT=path.json it also writes them there.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

import goldens
import upstream_helpers as uh
from evict3r_jax import model, stream
from weights_convert import convert_state_dict

pytestmark = pytest.mark.upstream

TOL = 1e-4
OUTPUTS = ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"]


def spec(seed, *, embed, depth, heads, cam_depth, cam_heads, features, out_channels, layers, hw, clip_bs,
         stream_frames, mlp=4.0, regs=4, rope=100, cam_mlp=4, dino=None, **extra):
    """A make_goldens-style spec: upstream constructor kwargs plus image sizes and run shapes."""
    agg = dict(img_size=518, patch_size=14, embed_dim=embed, depth=depth, num_heads=heads, mlp_ratio=mlp,
               num_register_tokens=regs, patch_embed="conv", rope_freq=rope)
    if dino is not None:  # replaces aggregator.patch_embed; upstream's Aggregator shares num_register_tokens
        dino = dict(dict(patch_size=14, embed_dim=embed, num_heads=heads, mlp_ratio=4, num_register_tokens=regs,
                         interpolate_antialias=True, interpolate_offset=0.0, block_chunks=0, init_values=1.0),
                    **dino)
    return dict(seed=seed, aggregator=agg, dino=dino,
                camera_head=dict(dim_in=2 * embed, trunk_depth=cam_depth, num_heads=cam_heads, mlp_ratio=cam_mlp),
                dpt_common=dict(dim_in=2 * embed, patch_size=14, features=features, out_channels=out_channels,
                                intermediate_layer_idx=layers),
                hw=hw, clip_bs=clip_bs, stream_frames=stream_frames, **extra)


CONFIGS = {
    # conv patch embed, 4 heads of 16, portrait 5x3 patches, DPT levels out of order and repeated
    "conv_e64_portrait": spec(
        5100, embed=64, depth=3, heads=4, cam_depth=1, cam_heads=4, features=32, out_channels=[16, 32, 64, 64],
        layers=[2, 0, 1, 2], hw=(70, 42), clip_bs=(2, 3), stream_frames=4),
    # conv, 3 heads of 32, 2 registers, RoPE base 50, MLP ratio 2, camera MLP ratio 2, 4x7 patches
    "conv_e96_r2_wide": spec(
        5200, embed=96, depth=5, heads=3, mlp=2.0, regs=2, rope=50, cam_depth=2, cam_heads=6, cam_mlp=2,
        features=24, out_channels=[12, 24, 48, 96], layers=[1, 2, 3, 4], hw=(56, 98), clip_bs=(2, 2),
        stream_frames=5),
    # DINOv2-register encoder with a 7x7 grid resized to 6x9 (shrinks H, grows W)
    "dino_e64_7x7to6x9": spec(
        5300, embed=64, depth=4, heads=4, cam_depth=2, cam_heads=4, features=32, out_channels=[16, 32, 48, 64],
        layers=[0, 2, 1, 3], hw=(84, 126), clip_bs=(2, 2), stream_frames=4,
        dino=dict(img_size=98, depth=3), final_conv_scale=dict(depth_head=1.5, point_head=1.5)),
    # DINOv2 with a 4x4 grid grown to 8x5, 2 registers (DINO and aggregator), 6 heads of 16 in the aggregator
    "dino_e96_r2_4x4to8x5": spec(
        5400, embed=96, depth=2, heads=6, regs=2, cam_depth=1, cam_heads=3, features=16,
        out_channels=[8, 16, 32, 32], layers=[0, 0, 1, 1], hw=(112, 70), clip_bs=(2, 2), stream_frames=4,
        dino=dict(img_size=56, depth=2, num_heads=3), fov_bias_offset=0.5),
    # the full-width path: real vit_large DINO width (1024, 16 heads, 37x37 grid), real DPT widths, reduced depths
    "full_width_dinov2_l_518x392": spec(
        5500, embed=1024, depth=2, heads=16, cam_depth=1, cam_heads=16, features=256,
        out_channels=[256, 512, 1024, 1024], layers=[0, 1, 1, 1], hw=(392, 518), clip_bs=(1, 2),
        stream_frames=3, dino=dict(img_size=518, depth=2)),
}

ERRORS: dict[tuple[str, str], dict[str, float]] = {}


@pytest.fixture(scope="module", autouse=True)
def parity_table():
    yield
    if not ERRORS:
        return
    keys = OUTPUTS + ["extrinsic", "intrinsic", "pose_enc_iters", "agg_layers_max"]
    lines = ["", "max|jax - torch| / max|torch|  (upstream live)",
             "| config | run | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 2)]
    for (name, run), errs in ERRORS.items():
        lines.append(f"| {name} | {run} | " + " | ".join(f"{errs[k]:.1e}" if k in errs else "-" for k in keys)
                     + " |")
    print("\n".join(lines))
    path = os.environ.get("PARITY_REPORT")
    if path:
        with open(path, "w") as f:
            json.dump({f"{n}/{r}": e for (n, r), e in ERRORS.items()}, f, indent=1)


@pytest.fixture(scope="module", params=list(CONFIGS))
def case(request, upstream_src):
    """(name, our config, converted params, upstream model); module-scoped and parametrised, so pytest runs both
    tests of a config together and holds one model at a time (the full-width one is about 1 GB per side)."""
    name = request.param
    cfg = uh.model_config(CONFIGS[name])
    torch_model, sd = uh.build(upstream_src, CONFIGS[name])
    params, report = convert_state_dict(sd, cfg)
    assert report.ok and not report.skipped, report.summary()
    del sd
    return name, cfg, params, torch_model


def camera_err(ours, theirs) -> float:
    """rel_err over the finite entries, after requiring identical non-finite entries: a FoV that the ReLU
    clips to 0 gives an infinite focal length on both sides (dino_e96_r2_4x4to8x5 has such frames)."""
    ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
    finite = np.isfinite(theirs)
    if not np.array_equal(np.isfinite(ours), finite) or not np.array_equal(ours[~finite], theirs[~finite]):
        return float("inf")
    return goldens.rel_err(ours[finite], theirs[finite])


def check(name, run, errs):
    ERRORS[(name, run)] = errs
    bad = {k: v for k, v in errs.items() if not v <= TOL}
    assert not bad, f"{name} {run}: relative errors above {TOL}: {bad}"


def theirs(ref, prefix, key):
    x = ref[f"{prefix}/{key}"]
    return x[..., 0] if key == "depth" else x  # upstream depth keeps a trailing channel axis


def test_clip_forward_matches_upstream(upstream_src, case):
    name, cfg, params, torch_model = case
    s = CONFIGS[name]
    b, n = s["clip_bs"]
    imgs = uh.images(upstream_src, s["seed"] + 1, b, n, *s["hw"])
    ref = uh.run_clip(upstream_src, torch_model, imgs)
    out = model.forward(params, uh.to_hwc(imgs), cfg=cfg, collect=tuple(range(cfg.depth)))
    errs = {k: goldens.rel_err(out[k], theirs(ref, "clip", k)) for k in OUTPUTS}
    errs["pose_enc_iters"] = goldens.rel_err(out["pose_enc_iterations"], ref["clip/pose_enc_iters"])
    errs["agg_layers_max"] = max(goldens.rel_err(out["layers"][l], ref[f"clip/agg/{l}"]) for l in range(cfg.depth))
    extr, intr = uh.extri_intri(upstream_src, ref["clip/pose_enc"], s["hw"])
    errs["extrinsic"] = camera_err(out["extrinsic"], extr)
    errs["intrinsic"] = camera_err(out["intrinsic"], intr)
    check(name, f"clip B={b} S={n}", errs)


def test_streaming_matches_upstream_inference(upstream_src, case):
    """Our default camera mode ("upstream") against upstream ``inference()`` frame by frame."""
    name, cfg, params, torch_model = case
    s = CONFIGS[name]
    n = s["stream_frames"]
    imgs = uh.images(upstream_src, s["seed"] + 2, 1, n, *s["hw"])
    ref = uh.run_stream(upstream_src, torch_model, imgs)
    frames = uh.to_hwc(imgs)[0]
    state = stream.init_state(cfg, frames.shape[1:3], capacity_frames=n)
    step = stream.make_step(cfg, camera_mode="upstream", collect=tuple(range(cfg.depth)))
    outs = []
    for frame in frames:
        out, state = step(params, state, frame)
        outs.append(jax.tree_util.tree_map(np.asarray, out))
    stacked = {k: np.stack([o[k] for o in outs]) for k in OUTPUTS + ["extrinsic", "intrinsic", "layers"]}
    errs = {k: goldens.rel_err(stacked[k], theirs(ref, "stream", k)) for k in OUTPUTS}
    extr, intr = uh.extri_intri(upstream_src, ref["stream/pose_enc"][None], s["hw"])
    errs["extrinsic"] = camera_err(stacked["extrinsic"], extr[0])
    errs["intrinsic"] = camera_err(stacked["intrinsic"], intr[0])
    errs["agg_layers_max"] = max(goldens.rel_err(stacked["layers"][:, l], ref[f"stream/agg/{l}"])
                                 for l in range(cfg.depth))
    check(name, f"stream S={n}", errs)
