"""Loading the upstream-made golden vectors of tests/golden/ (see tests/golden/README.md)."""

from __future__ import annotations

import json
import os

import numpy as np

from evict3r_jax.config import DinoConfig, ModelConfig

GOLDEN_DIR = os.path.join(os.path.dirname(__file__), "golden")


def config_from_upstream_kwargs(meta: dict) -> ModelConfig:
    """Our ModelConfig for the upstream constructor kwargs a golden records."""
    agg, cam, dpt, dino = meta["aggregator"], meta["camera_head"], meta["depth_head"], meta.get("dino")
    return ModelConfig(
        patch_size=agg["patch_size"], embed_dim=agg["embed_dim"], depth=agg["depth"], num_heads=agg["num_heads"],
        mlp_ratio=agg["mlp_ratio"], num_register_tokens=agg["num_register_tokens"],
        patch_embed="conv" if dino is None else "dinov2",
        dino=None if dino is None else DinoConfig(embed_dim=dino["embed_dim"], depth=dino["depth"],
                                                  num_heads=dino["num_heads"], mlp_ratio=dino["mlp_ratio"],
                                                  num_register_tokens=dino["num_register_tokens"],
                                                  img_size=dino["img_size"]),
        rope_freq=agg["rope_freq"], camera_trunk_depth=cam["trunk_depth"], camera_num_heads=cam["num_heads"],
        camera_mlp_ratio=cam["mlp_ratio"], dpt_features=dpt["features"],
        dpt_out_channels=tuple(dpt["out_channels"]), dpt_layers=tuple(dpt["intermediate_layer_idx"]),
        with_track_head=False,
    )


def load(name: str):
    """(cfg, torch-keyed state dict of numpy arrays, all golden arrays, metadata)."""
    with open(os.path.join(GOLDEN_DIR, f"{name}.json")) as f:
        meta = json.load(f)
    arrays = dict(np.load(os.path.join(GOLDEN_DIR, f"{name}.npz")))
    weights = arrays
    if meta["weights"].get("file", f"{name}.npz") != f"{name}.npz":
        weights = dict(np.load(os.path.join(GOLDEN_DIR, meta["weights"]["file"])))
    sd = {k[3:]: v for k, v in weights.items() if k.startswith("sd/")}
    return config_from_upstream_kwargs(meta), sd, arrays, meta


def images_hwc(arrays) -> np.ndarray:
    """Golden images [B, S, 3, H, W] as our layout [B, S, H, W, 3]."""
    return np.ascontiguousarray(arrays["images"].transpose(0, 1, 3, 4, 2))


def rel_err(ours, theirs) -> float:
    """max|ours - theirs| / max|theirs|: the parity measure of the issue."""
    ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
    return float(np.abs(ours - theirs).max() / max(np.abs(theirs).max(), 1e-30))


def load_evict3r():
    """The official-Evict3R goldens (tests/golden/evict3r/README.md): (cfg, state dict, arrays, metadata)."""
    folder = os.path.join(GOLDEN_DIR, "evict3r")
    with open(os.path.join(folder, "ev_tiny.json")) as f:
        meta = json.load(f)
    arrays = dict(np.load(os.path.join(folder, "ev_tiny.npz")))
    sd = {k[3:]: v for k, v in arrays.items() if k.startswith("sd/")}
    kwargs = {"aggregator": meta["aggregator_kwargs"], "camera_head": meta["camera_head_kwargs"],
              "depth_head": meta["depth_head_kwargs"]}
    return config_from_upstream_kwargs(kwargs), sd, arrays, meta
