"""Track-head training (evict3r_jax.train.track_train): the loss falls over a few steps, only the track head
changes, a resumed run equals an uninterrupted one; the shipped track head loads onto the shipped weights and
beats the zero-motion baseline on a held-out sequence (evict3r_jax.train.track_eval)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, model, pretrained, track_truth
from evict3r_jax.train import data, track_eval, track_train

# One set of options for every training test, so that they share one compilation.
TINY = dict(preset="tiny_track", base=None, steps=6, batch=1, frames=3, queries=8, size=(56, 56), lr=2e-3,
            warmup=0, min_lr_ratio=0.5, progress=False, log_every=1, checkpoint_every=3)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


@pytest.mark.slow  # heavy; run with -m slow
def test_a_few_steps_lower_the_track_loss(tmp_path):
    opts = track_train.TrackTrainOptions(**TINY, out=str(tmp_path))
    cfg = config.preset(opts.preset)
    optimizer, step = track_train.compiled_step(cfg, opts)
    params = track_train.base_params(None, cfg, seed=0)
    frozen = {k: v for k, v in params.items() if k != "track_head"}
    head = jax.tree_util.tree_map(jnp.asarray, params["track_head"])
    state = optimizer.init(head)
    batch = track_train.training_batch(opts, 0)
    assert batch["tracks"].shape == (1, 3, 8, 2) and batch["pair_init"].shape == (1, 2, 8, 2)
    losses = []
    for _ in range(8):
        head, state, metrics = step(head, state, frozen, batch)
        assert np.isfinite(float(metrics["loss"]))
        losses.append(float(metrics["loss"]))
    assert losses[-1] < 0.8 * losses[0], losses


def test_only_the_track_head_trains_and_resume_equals_one_run(tmp_path):
    whole = track_train.train(track_train.TrackTrainOptions(**TINY, out=str(tmp_path / "whole")))
    base = track_train.base_params(None, config.preset("tiny_track"), seed=0)
    for name in ("aggregator", "camera_head", "depth_head", "point_head"):
        for a, b in zip(_leaves(whole["params"][name]), _leaves(base[name])):
            np.testing.assert_array_equal(a, b)
    assert any(np.abs(a - b).max() > 0 for a, b in zip(_leaves(whole["params"]["track_head"]),
                                                        _leaves(base["track_head"])))
    split = track_train.TrackTrainOptions(**{**TINY, "out": str(tmp_path / "split")})
    first = track_train.train(dataclasses.replace(split, stop_at=3))
    assert first["step"] == 3
    second = track_train.train(split)
    assert second["step"] == 6
    for a, b in zip(_leaves(second["params"]["track_head"]), _leaves(whole["params"]["track_head"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    steps = [json.loads(line)["step"] for line in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 6
    cfg, params, step = track_train.trained_params(tmp_path / "split")
    assert step == 6 and cfg == config.tiny_track()


def test_the_frozen_part_comes_from_the_base_weights(tmp_path):
    cfg = config.tiny_track()
    stored = model.init_params(cfg.replace(with_track_head=False), seed=5)
    path = pretrained.save_params_npz(tmp_path / "base.npz", stored)
    params = track_train.base_params(str(path), cfg, seed=1)
    for a, b in zip(_leaves({k: v for k, v in params.items() if k != "track_head"}), _leaves(stored)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        track_train.base_params(str(path), config.small_track())


def test_loss_counts_position_only_on_visible_points():
    tracks = jnp.zeros((1, 2, 3, 2))
    visible = jnp.array([[[True, True, True], [True, False, True]]])
    iters = jnp.zeros((2, 1, 2, 3, 2)).at[:, 0, 1, 1].set(50.0)  # wrong only where not visible
    out = dict(track_iterations=iters, track_vis=jnp.where(visible, 0.99, 0.01), track_conf=jnp.full((1, 2, 3), 0.5))
    _, terms = track_train.track_loss(out, tracks, visible)
    assert float(terms["track"]) == 0.0 and float(terms["err_px"]) == 0.0
    assert float(terms["vis_acc"]) == 1.0 and float(terms["vis"]) < 0.02


SHIPPED = "small_scenes_track"


@pytest.fixture(scope="module")
def shipped():
    return pretrained.load_pretrained(SHIPPED)


def test_shipped_track_head_loads_on_the_shipped_weights(shipped):
    cfg, params = shipped
    assert cfg == config.small_track() and cfg.with_track_head
    info = pretrained.pretrained_info(SHIPPED)
    assert info["base"] == pretrained.DEFAULT_NAME and tuple(info["size"]) == pretrained.image_size()
    _, base = pretrained.load_pretrained(pretrained.DEFAULT_NAME)
    for name in base:
        for a, b in zip(_leaves(params[name]), _leaves(base[name])):
            np.testing.assert_array_equal(a, b)
    abstract = model.abstract_params(cfg)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(abstract)
    size = (pretrained.WEIGHTS_DIR / SHIPPED / pretrained.PARAMS_FILE).stat().st_size
    assert size < 10 * 2**20


def test_shipped_track_head_beats_zero_motion_on_a_held_out_sequence(shipped):
    """The streaming tracker (mode "query") with the shipped head against the track = query baseline, on a held-out
    scene (README, Point tracking: the clip forward is barely better than the baseline, so it is only run here)."""
    cfg, params = shipped
    width, height = pretrained.image_size(SHIPPED)
    seq = data.held_out_sequence(0, 12, (width, height))
    queries = track_truth.grid_queries((height, width), 6)
    truth = track_truth.ground_truth_tracks(seq, queries)
    preds = track_eval.predictions(jax.tree_util.tree_map(jnp.asarray, params), cfg, seq.images, queries,
                                   ("clip", "stream_query", "zero_motion"))
    scores = {m: track_eval.summarise(*track_eval.errors(*preds[m], truth)) for m in preds}
    zero, query = scores["zero_motion"], scores["stream_query"]
    assert query["median_px"] < 0.85 * zero["median_px"] and query["mean_px"] < 0.95 * zero["mean_px"], scores
    assert np.isfinite(scores["clip"]["mean_px"]) and preds["clip"][0].shape == (12, 36, 2)
