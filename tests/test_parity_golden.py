"""The converter plus the JAX model reproduce upstream's clip forward and streaming inference.

Goldens: tests/golden/{tiny_conv,tiny_dino,tiny_conv_b2}.npz, made by tests/golden/make_goldens.py with the
upstream torch code. Measure: max|jax - torch| / max|torch| <= 1e-4 on every output (float32, highest precision).
"""

import functools

import numpy as np
import pytest

import goldens
from evict3r_jax import model, stream
from weights_convert import convert_state_dict

TOL = 1e-4
OUTPUTS = ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"]


@functools.lru_cache(maxsize=None)
def converted(name):
    cfg, sd, arrays, _ = goldens.load(name)
    params, report = convert_state_dict(sd, cfg)
    return cfg, params, arrays


def golden_output(arrays, prefix, key):
    x = arrays[f"{prefix}/{key}"]
    return x[..., 0] if key == "depth" else x  # upstream depth carries a trailing channel axis


@pytest.mark.parametrize("name", ["tiny_conv", "tiny_dino", "tiny_conv_b2"])
def test_clip_forward_matches_upstream(name):
    cfg, params, g = converted(name)
    out = model.forward(params, goldens.images_hwc(g), cfg=cfg, collect=tuple(range(cfg.depth)))
    for key in OUTPUTS:
        assert goldens.rel_err(out[key], golden_output(g, "clip", key)) <= TOL, key
    assert goldens.rel_err(out["pose_enc_iterations"], g["clip/pose_enc_iters"]) <= TOL
    for layer in range(cfg.depth):
        assert goldens.rel_err(out["layers"][layer], g[f"clip/agg/{layer}"]) <= TOL, layer


@pytest.mark.parametrize("name", ["tiny_conv", "tiny_dino"])
def test_streaming_matches_upstream_inference(name):
    """Default camera mode reproduces upstream inference(), whose camera cache mixes iterations (spec C.5)."""
    cfg, params, g = converted(name)
    frames = goldens.images_hwc(g)[0]
    outs = list(stream.run_stream(params, cfg, frames, capacity_frames=len(frames)))
    for key in OUTPUTS:
        ours = np.stack([o[key] for o in outs])
        assert goldens.rel_err(ours, golden_output(g, "stream", key)) <= TOL, key


def test_streaming_aggregator_layers_match_upstream():
    cfg, params, g = converted("tiny_dino")
    frames = goldens.images_hwc(g)[0]
    state = stream.init_state(cfg, frames.shape[1:3], capacity_frames=len(frames))
    step_fn = stream.make_step(cfg, collect=tuple(range(cfg.depth)))
    for t, frame in enumerate(frames):
        out, state = step_fn(params, state, frame)
        for layer in range(cfg.depth):
            assert goldens.rel_err(out["layers"][layer], g[f"stream/agg/{layer}"][t]) <= TOL


def test_upstream_stream_camera_differs_from_clip_but_per_iteration_mode_matches_clip():
    cfg, params, g = converted("tiny_conv")
    frames = goldens.images_hwc(g)[0]
    assert goldens.rel_err(g["stream/pose_enc"], g["clip/pose_enc"][0]) > 1e-2  # the upstream quirk is real
    outs = list(stream.run_stream(params, cfg, frames, capacity_frames=len(frames), camera_mode="per_iteration"))
    for key in OUTPUTS:
        ours = np.stack([o[key] for o in outs])
        assert goldens.rel_err(ours, golden_output(g, "clip", key)[0]) <= TOL, key
