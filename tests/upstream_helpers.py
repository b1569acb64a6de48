"""Building upstream StreamVGGT models live (random weights) and running them, for tests/test_upstream_live.py.

Nothing here is upstream code: the upstream package is imported at run time from the path in STREAMVGGT_SRC,
through tests/golden/make_goldens.py (stub modules for transformers / huggingface_hub, the model assembly without
the track head, the seeded re-initialisation that leaves no block near identity, and the forward hooks).
"""

from __future__ import annotations

import functools
import os
import sys

import numpy as np

import goldens

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden"))
import make_goldens  # noqa: E402

# Upstream's DPT output activations (StreamVGGT.__init__), as make_goldens uses them.
dpt_kwargs = make_goldens.dpt_kwargs


@functools.lru_cache(maxsize=None)
def upstream(src: str, threads: int = 2):
    """The upstream modules (namespace of make_goldens.import_upstream) and torch, set up for float32 CPU."""
    U = make_goldens.import_upstream(src)
    import torch

    torch.set_num_threads(threads)
    torch.set_default_dtype(torch.float32)
    return U, torch


def model_config(spec: dict):
    """Our ModelConfig for a make_goldens-style spec (aggregator / dino / camera_head / dpt_common kwargs)."""
    return goldens.config_from_upstream_kwargs(dict(aggregator=spec["aggregator"], dino=spec["dino"],
                                                    camera_head=spec["camera_head"],
                                                    depth_head=dpt_kwargs(spec, "depth_head")))


def build(src: str, spec: dict):
    """(upstream model with re-initialised random weights, its state dict as float32 numpy arrays)."""
    U, torch = upstream(src)
    torch.manual_seed(spec["seed"])  # constructors draw from the global RNG; every value is overwritten
    spec = {"final_conv_scale": dict(depth_head=1.0, point_head=1.0), "fov_bias_offset": 1.0, **spec}
    model = make_goldens.build_model(torch, U, spec)
    sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    return model, sd


def images(src: str, seed: int, b: int, s: int, h: int, w: int):
    """Smooth random images [B, S, 3, H, W] (torch) in [0, 1], as the goldens use."""
    _, torch = upstream(src)
    return make_goldens.make_images(torch, seed, b, s, h, w)


def to_hwc(images_t) -> np.ndarray:
    """Torch [B, S, 3, H, W] -> numpy [B, S, H, W, 3] (our layout)."""
    return np.ascontiguousarray(images_t.numpy().transpose(0, 1, 3, 4, 2))


def run_clip(src: str, model, images_t) -> dict:
    """Upstream ``forward`` over the clip: {"clip/depth", ..., "clip/pose_enc_iters", "clip/agg/{l}"}."""
    _, torch = upstream(src)
    with torch.no_grad():
        out, _ = make_goldens.run_clip(torch, model, images_t)
    return out


def run_stream(src: str, model, images_t) -> dict:
    """Upstream ``inference`` frame by frame (B = 1): {"stream/depth", ..., "stream/agg/{l}"}."""
    _, torch = upstream(src)
    with torch.no_grad():
        out, _ = make_goldens.run_stream(torch, model, images_t)
    return out


def extri_intri(src: str, pose_enc: np.ndarray, image_hw: tuple[int, int]):
    """Upstream ``pose_encoding_to_extri_intri`` of pose encodings [B, S, 9] (numpy in, numpy out)."""
    U, torch = upstream(src)
    with torch.no_grad():
        extr, intr = U.pose_enc.pose_encoding_to_extri_intri(torch.from_numpy(np.asarray(pose_enc, np.float32)),
                                                             image_size_hw=tuple(image_hw))
    return extr.numpy(), intr.numpy()
