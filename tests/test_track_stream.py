"""The streaming tracker (evict3r_jax.track_stream): query-frame mode equals the tracker it claims to run, slots
with a validity mask never recompile and never leak into valid tracks."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, model, stream, track_stream
from evict3r_jax.heads import track

HW = (56, 56)
Q = 6


def condition(params, cfg):
    """Random weights make the refinement chaotic (the flow embedding's ~1000 rad/px frequencies turn an ulp into
    ~100x more per iteration; tests/golden/track/README.md): damp those channels and the coordinate update, as
    the goldens do, so that equal computations in another order agree."""
    uf = params["track_head"]["tracker"]["updateformer"]
    uf["input_norm"]["scale"] = uf["input_norm"]["scale"].copy()
    uf["input_norm"]["scale"][: cfg.track.features] *= 1e-2
    uf["flow_head"] = {k: v * 0.3 for k, v in uf["flow_head"].items()}
    return params


@functools.lru_cache(maxsize=None)
def setup():
    cfg = config.tiny_track()
    params = condition(model.init_params(cfg, seed=3), cfg)
    frames = np.random.default_rng(0).random((4, *HW, 3)).astype(np.float32)
    step = stream.make_step(cfg, collect=cfg.collected_layers)
    state = stream.init_state(cfg, HW, capacity_frames=len(frames))
    layers = []
    for frame in frames:
        out, state = step(params, state, frame)
        layers.append(out["layers"])
    points = np.array([[3.0, 4.0], [20.5, 30.25], [50.0, 10.0], [40.0, 40.0], [0.0, 55.0], [27.0, 27.0]], np.float32)
    return cfg, params, frames, layers, points


@functools.lru_cache(maxsize=None)
def compiled(mode="query", init="last"):
    cfg = setup()[0]
    return track_stream.make_step(cfg, HW, mode=mode, init=init)


def run(mode, init, schedule, state=None):
    """schedule: per frame, (points, slots, drop) for track_stream.queries, or None."""
    cfg, params, _, layers, _ = setup()
    fn = compiled(mode, init)
    state = track_stream.init_state(cfg, HW, num_slots=Q) if state is None else state
    outs = []
    with jax.default_matmul_precision("highest"):
        for lay, sched in zip(layers, schedule):
            args = track_stream.queries(Q, *(sched or ()))
            out, state = fn(params, state, lay, *args)
            outs.append(jax.tree_util.tree_map(np.asarray, out))
    return outs, state


@pytest.mark.slow
def test_query_mode_is_the_two_frame_tracker_against_the_query_frame():
    """Each frame t is upstream's tracker on [query frame, frame t] (init at the query)."""
    cfg, params, _, layers, points = setup()
    outs, _ = run("query", "query", [(points,), None, None, None])
    fm = [track_stream.frame_features(params, cfg, lay, cfg.collected_layers, HW) for lay in layers]
    np.testing.assert_array_equal(outs[0]["track"], points)
    with jax.default_matmul_precision("highest"):
        for t in (1, 3):
            pair = np.concatenate([fm[0], fm[t]])[None]  # [1, 2, h, w, c], already normalised
            query = track.query_context(cfg.track, pair[:, 0], points[None])
            coords, vis, conf = track.refine(params["track_head"]["tracker"], cfg.track, query, pair[:, 1:], None,
                                             cfg.track.iterations)
            np.testing.assert_allclose(outs[t]["track"], coords[-1][0, 1], rtol=0, atol=5e-3)  # px, jit vs eager
            np.testing.assert_allclose(outs[t]["track_vis"], vis[0, 1], atol=1e-3)
            np.testing.assert_allclose(outs[t]["track_conf"], conf[0, 1], atol=1e-3)
    assert np.abs(outs[3]["track"] - points).max() > 0.5  # the tracks move


@pytest.mark.slow
def test_two_frame_stream_equals_the_clip_forward():
    """On a two-frame clip, streaming and the clip forward see the same aggregator tokens (spec C.7)."""
    cfg, params, frames, _, points = setup()
    outs, _ = run("query", "last", [(points,), None])
    with jax.default_matmul_precision("highest"):
        clip = model.forward(params, frames[None, :2], points[None], cfg=cfg)
    np.testing.assert_allclose(outs[1]["track"], clip["track"][0, 1], atol=1e-3)
    np.testing.assert_allclose(outs[1]["track_vis"], clip["track_vis"][0, 1], atol=1e-4)


def test_invalid_slots_do_not_change_valid_tracks():
    """Garbage in invalid slots (other slot order too) leaves the valid tracks as they are."""
    cfg, _, _, _, points = setup()
    full, _ = run("query", "last", [(points[:3],), None, None, None])
    rng = np.random.default_rng(1)
    garbage = {k: jnp.asarray(rng.standard_normal(v.shape) * 50, v.dtype) if v.dtype == np.float32 else v
               for k, v in track_stream.init_state(cfg, HW, num_slots=Q).items()}
    mixed, _ = run("query", "last", [(points[:3], [3, 4, 5]), None, None, None], state=garbage)
    for t in range(4):
        np.testing.assert_allclose(mixed[t]["track"][3:], full[t]["track"][:3], atol=1e-3)
        np.testing.assert_allclose(mixed[t]["track_vis"][3:], full[t]["track_vis"][:3], atol=1e-4)
        assert mixed[t]["track_valid"].tolist() == [False] * 3 + [True] * 3


def test_adding_and_dropping_points_mid_stream_never_recompiles():
    _, _, _, _, points = setup()
    outs, state = run("query", "last", [(points[:2],), None, (points[2:5], [2, 3, 4]), (None, None, [0])])
    assert outs[1]["track_valid"].tolist() == [True, True, False, False, False, False]
    assert outs[3]["track_valid"].tolist() == [False, True, True, True, True, False]
    np.testing.assert_array_equal(outs[2]["track"][2:5], points[2:5])  # added on frame 2: starts at its query
    assert np.abs(outs[3]["track"][2:5] - points[2:5]).max() > 0.1  # and is tracked from frame 3 on
    np.testing.assert_array_equal(outs[3]["track"][0], outs[2]["track"][0])  # a dropped slot keeps its last track
    assert state["query_frame"].tolist()[:5] == [0, 0, 2, 2, 2] and int(state["frame"]) == 4
    assert compiled("query", "last")._cache_size() == 1


@pytest.mark.slow
def test_upstream_mode_never_moves_the_points():
    _, _, _, _, points = setup()
    outs, _ = run("upstream", "last", [(points,), None, None, None])
    for out in outs:
        np.testing.assert_array_equal(out["track"], points)
    assert np.abs(outs[3]["track_vis"] - outs[0]["track_vis"]).max() > 0  # only vis / conf change


def test_bad_arguments():
    cfg = setup()[0]
    with pytest.raises(ValueError, match="too small"):
        track_stream.init_state(cfg.replace(track=cfg.track.__class__(**{**cfg.track.__dict__, "corr_levels": 7})),
                                HW, num_slots=4)
    with pytest.raises(ValueError, match="no track head"):
        track_stream.init_state(config.tiny(), HW, num_slots=4)
    with pytest.raises(ValueError, match="7 points for 6 slots"):
        track_stream.queries(Q, np.zeros((7, 2)))
    with pytest.raises(ValueError, match="mode"):
        track_stream.make_step(cfg, HW, mode="window")
