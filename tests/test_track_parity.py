"""The track head reproduces upstream: per-op goldens, the clip forward and the (degenerate) streaming inference.

Goldens: tests/golden/track/ (made by tests/golden/track/make_track_goldens.py with the upstream torch code).
Measure: max|jax - torch| / max|torch| <= 1e-4 (float32, highest matmul precision).
"""

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import goldens
from evict3r_jax import model, stream, track_stream
from evict3r_jax.config import TrackConfig
from evict3r_jax.heads import track
from flax import nnx
from weights_convert import convert_state_dict, rules
from weights_convert.convert import _unflatten

TOL = 1e-4
TRACK_DIR = os.path.join(goldens.GOLDEN_DIR, "track")
OUTPUTS = ["track", "track_vis", "track_conf"]


def track_config(meta: dict) -> TrackConfig:
    fe, t, uf = meta["feature_extractor"], meta["tracker"], meta["updateformer"]
    assert uf["space_depth"] == uf["time_depth"] == t["depth"] and uf["mlp_ratio"] == 4.0
    return TrackConfig(features=fe["features"], out_channels=tuple(fe["out_channels"]),
                       layers=tuple(fe["intermediate_layer_idx"]), iterations=meta.get("iters", 4),
                       stride=t["stride"], corr_levels=t["corr_levels"], corr_radius=t["corr_radius"],
                       hidden_size=t["hidden_size"], depth=t["depth"], num_heads=uf["num_heads"],
                       num_virtual_tracks=uf["num_virtual_tracks"], max_scale=float(t["max_scale"]))


@functools.lru_cache(maxsize=None)
def load(name):
    """(cfg, params converted from the base golden's and this golden's state dicts, arrays, metadata)."""
    with open(os.path.join(TRACK_DIR, f"{name}.json")) as f:
        meta = json.load(f)
    arrays = dict(np.load(os.path.join(TRACK_DIR, f"{name}.npz")))
    base_cfg, sd, _, _ = goldens.load(meta["base_model"]["config"])
    sd = {**sd, **{k[3:]: v for k, v in arrays.items() if k.startswith("sd/")}}
    cfg = base_cfg.replace(with_track_head=True, track=track_config(meta["track_head"]))
    params, report = convert_state_dict(sd, cfg)
    assert report.ok and not report.skipped
    return cfg, params, arrays, meta


def images(arrays):
    return (arrays["images_u8"].astype(np.float32) / np.float32(255.0)).transpose(0, 1, 3, 4, 2)


# ----------------------------------------------------------------------------------------------- per-op
@pytest.fixture(scope="module")
def ops():
    return dict(np.load(os.path.join(TRACK_DIR, "track_ops.npz")))


@pytest.mark.parametrize("hw", ["5x7", "1x6", "1x1"])
@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_bilinear_sampler_matches_grid_sample(ops, hw, padding):
    """align_corners=True, pixel coordinates, points outside; a 1-pixel axis sends every coordinate to 0."""
    x = ops[f"bilinear_{hw}/input"].transpose(0, 2, 3, 1)                  # [2, H, W, 3]
    coords = ops[f"bilinear_{hw}/coords"]                                  # [2, 4, 5, 2]
    ours = jax.vmap(lambda f, c: track.bilinear_sample(f, c, padding))(x, coords)
    assert goldens.rel_err(ours, ops[f"bilinear_{hw}/out_{padding}"].transpose(0, 2, 3, 1)) <= 1e-6


def test_zero_and_border_padding_differ_outside():
    """The two paddings the tracker uses really differ for points outside the map (the goldens would catch a swap)."""
    fmap = jnp.arange(12.0).reshape(3, 4, 1) + 1
    pts = jnp.array([[-1.0, 1.0], [1.5, 1.0]])
    zeros, border = track.bilinear_sample(fmap, pts, "zeros"), track.bilinear_sample(fmap, pts, "border")
    assert float(zeros[0, 0]) == 0.0 and float(border[0, 0]) == 5.0
    np.testing.assert_allclose(zeros[1], border[1])


def test_sample_features4d(ops):
    x = ops["sample4d/input"].transpose(0, 2, 3, 1)
    ours = jax.vmap(lambda f, c: track.bilinear_sample(f, c, "border"))(x, ops["sample4d/coords"])
    assert goldens.rel_err(ours, ops["sample4d/out"]) <= 1e-6


def test_correlation_pyramid_lookup_matches_corr_block(ops):
    """CorrBlock.corr_sample (4 levels down to 1x1, radius 2, zero padding, its x-slow window order)."""
    with jax.default_matmul_precision("highest"):
        fm = ops["corr/fmaps"][0].transpose(0, 2, 3, 1)                   # [S, H, W, C]
        levels = track.pyramid(jnp.asarray(fm), 4)
        windows = jax.vmap(lambda *a: track.correlation_windows(list(a[:-1]), a[-1], 2))(*levels,
                                                                                        ops["corr/coords"][0])
        ours = track.correlate(jnp.asarray(ops["corr/targets"][0]), windows)
    assert goldens.rel_err(ours, ops["corr/out"][0]) <= 1e-5


def test_flow_and_position_embeddings(ops):
    assert goldens.rel_err(track.flow_embedding(jnp.asarray(ops["emb2d/xy"]), 16), ops["emb2d/out"]) <= 1e-6
    ys, xs = np.meshgrid(np.arange(5.0), np.arange(7.0), indexing="ij")
    grid = jnp.asarray(np.stack([xs, ys], -1), jnp.float32)
    ours = track.sample_pos_embed(grid, (5, 7), 28)
    assert goldens.rel_err(ours, ops["sincos/out"][0].transpose(1, 2, 0)) <= 1e-6


def test_tracker_on_random_feature_maps(ops):
    meta = json.load(open(os.path.join(TRACK_DIR, "track_ops.json")))["ops"]["tracker"]
    t = track_config(dict(feature_extractor=dict(features=8, out_channels=[1, 1, 1, 1],
                                                  intermediate_layer_idx=[0, 0, 0, 0]),
                          tracker=meta["kwargs"], updateformer=meta["updateformer"], iters=meta["iters"]))
    p = tracker_params({k[len("tracker/sd/"):]: v for k, v in ops.items() if k.startswith("tracker/sd/")}, t)
    with jax.default_matmul_precision("highest"):
        coords, vis, conf = track.tracker(p, t, jnp.asarray(ops["tracker/query_points"]),
                                          jnp.asarray(ops["tracker/fmaps"].transpose(0, 1, 3, 4, 2)), iterations=3)
    assert goldens.rel_err(coords, ops["tracker/coords"]) <= TOL
    assert goldens.rel_err(vis, ops["tracker/vis"]) <= TOL
    assert goldens.rel_err(conf, ops["tracker/conf"]) <= TOL


def tracker_params(sd: dict, t: TrackConfig) -> dict:
    """A lone BaseTrackerPredictor state dict through the converter's rules onto our Tracker's tree."""
    prefix = "track_head/tracker/"
    flat, stacked = {}, {}
    for key, value in sd.items():
        rule, path, layer = rules.resolve("track_head.tracker." + key)
        value = rules.to_jax_layout(value, rule.layout)
        if layer is None:
            flat[path[len(prefix):]] = value
        else:
            stacked.setdefault(path[len(prefix):], {})[layer] = value
    flat.update({p: np.stack([v[i] for i in range(len(v))]) for p, v in stacked.items()})
    abstract = nnx.eval_shape(lambda: track.Tracker(t, rngs=nnx.Rngs(0)))
    expected = jax.tree_util.tree_map(lambda x: tuple(x.shape), nnx.to_pure_dict(nnx.split(abstract)[1]))
    tree = _unflatten(flat)
    assert jax.tree_util.tree_map(lambda x: tuple(x.shape), tree) == expected
    return tree


# ----------------------------------------------------------------------------------------------- model
@pytest.mark.parametrize("name", ["track_conv", "track_dino"])
def test_clip_forward_tracks_match_upstream(name):
    cfg, params, g, meta = load(name)
    with jax.default_matmul_precision("highest"):
        out = model.forward(params, images(g), g["query_points"], cfg=cfg)
    for key in OUTPUTS:
        assert goldens.rel_err(out[key], g[f"clip/{key}"]) <= TOL, key
    assert goldens.rel_err(out["track_iterations"], g["clip/track_iterations"]) <= TOL
    assert meta["clip_track_minus_query_max_abs"] > 1.0  # the clip tracks really move


@pytest.mark.parametrize("name", ["track_conv", pytest.param("track_dino", marks=pytest.mark.slow)])
def test_upstream_streaming_mode_matches_inference(name):
    """Upstream inference() tracks one frame at a time and pins frame 0: the track is the query, bit for bit."""
    cfg, params, g, meta = load(name)
    frames = images(g)[0]
    step = stream.make_step(cfg, collect=cfg.collected_layers)
    tstep = track_stream.make_step(cfg, frames.shape[1:3], mode="upstream")
    state = stream.init_state(cfg, frames.shape[1:3], capacity_frames=len(frames))
    q = g["query_points"][0]
    tstate = track_stream.init_state(cfg, frames.shape[1:3], num_slots=len(q))
    got = {k: [] for k in OUTPUTS}
    with jax.default_matmul_precision("highest"):
        for t, frame in enumerate(frames):
            out, state = step(params, state, frame)
            add = track_stream.queries(len(q), q if t == 0 else None)
            tout, tstate = tstep(params, tstate, out["layers"], *add)
            for key in OUTPUTS:
                got[key].append(np.asarray(tout[key]))
    np.testing.assert_array_equal(np.stack(got["track"]), np.broadcast_to(q, (len(frames), *q.shape)))
    np.testing.assert_array_equal(g["stream/track"], np.broadcast_to(q, (len(frames), *q.shape)))
    for key in OUTPUTS:
        assert goldens.rel_err(np.stack(got[key]), g[f"stream/{key}"]) <= TOL, key


# ----------------------------------------------------------------------------------------------- live upstream
@pytest.mark.upstream
@pytest.mark.parametrize("name,changes", [("track_conv", dict(track_seed=5100, image_seed=5101, query_seed=5102,
                                                              frames=4, height=126, width=140)),
                                          ("track_dino", dict(track_seed=6100, image_seed=6101, query_seed=6102,
                                                              batch=1, frames=3, height=70, width=98))])
def test_live_upstream_track_head(tmp_path, name, changes):
    """Fresh weights, images and sizes through the live upstream code (STREAMVGGT_SRC): clip and streaming."""
    src = os.environ.get("STREAMVGGT_SRC")
    if not src:
        pytest.skip("STREAMVGGT_SRC not set")
    import sys
    sys.path.insert(0, TRACK_DIR)
    import make_track_goldens as mtg

    import upstream_helpers
    U = mtg.import_track(src)
    _, torch = upstream_helpers.upstream(src)
    spec = {**mtg.CONFIGS[name], **changes}
    with torch.no_grad():
        mtg.run(torch, U, name, spec, str(tmp_path))
    meta = json.load(open(tmp_path / f"{name}.json"))
    g = dict(np.load(tmp_path / f"{name}.npz"))
    base_cfg, sd, _, _ = goldens.load(meta["base_model"]["config"])
    sd = {**sd, **{k[3:]: v for k, v in g.items() if k.startswith("sd/")}}
    cfg = base_cfg.replace(with_track_head=True, track=track_config(meta["track_head"]))
    params, _ = convert_state_dict(sd, cfg)
    with jax.default_matmul_precision("highest"):
        out = model.forward(params, images(g), g["query_points"], cfg=cfg)
    errs = {k: goldens.rel_err(out[k], g[f"clip/{k}"]) for k in OUTPUTS}
    assert all(e <= TOL for e in errs.values()), (errs, meta["upstream_f32_vs_f64_rel_err"])
