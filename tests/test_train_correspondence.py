"""Correspondence targets from the scene generator (rolled copies: the known shift; a rendered pair: reprojection
within half a patch) and the attention loss on the clip forward's logits (its value against a direct
computation, its gradient against a finite difference, and the trainer and probe options)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, model, scenes, track_truth
from evict3r_jax.train import correspondence as corr

PATCH = 14


def test_rolled_copy_targets_are_the_known_shift_and_the_wrapped_columns_are_not_visible():
    seq = scenes.random_sequence(5, 1, (112, 84))
    grid = (6, 8)
    for shift in (-2, 1, 3):
        clip = corr.rolled_copy(seq.depths[0], seq.extrinsics[0], seq.intrinsics[0], shift * PATCH)
        t = corr.correspondence_targets(clip, PATCH)
        assert t.pairs.tolist() == [[1, 0]]
        rows, cols = np.divmod(np.arange(48), grid[1])
        source = cols - shift
        inside = (source >= 0) & (source < grid[1])
        np.testing.assert_array_equal(t.visible[0], inside)
        hard = t.index[0][np.arange(48), t.weight[0].argmax(-1)]
        np.testing.assert_array_equal(hard[inside], (rows * grid[1] + source)[inside])
        np.testing.assert_allclose(t.weight[0][inside].max(-1), 1.0, atol=1e-3)   # a centre: one patch
        np.testing.assert_allclose(t.weight[0].sum(-1), inside.astype(np.float32), atol=1e-5)


def test_rendered_pair_targets_reproject_within_half_a_patch():
    seq = scenes.random_sequence(11, 3, (112, 84), span=0.1)
    t = corr.correspondence_targets(seq, PATCH)
    assert t.pairs.tolist() == [[1, 0], [2, 0], [2, 1]]
    centres = corr.patch_centres((6, 8), PATCH)
    nearest = np.rint(centres).astype(int)   # the renderer's own world point of the pixel nearest each centre
    for k, (ti, si) in enumerate(t.pairs):
        vis = t.visible[k]
        assert 0.3 < vis.mean() <= 1.0, (ti, si, vis.mean())
        world = seq.world_points[ti][nearest[:, 1], nearest[:, 0]].astype(np.float64)
        xy, _ = track_truth.project(world, seq.extrinsics[si], seq.intrinsics[si])
        hard = t.index[k][np.arange(len(vis)), t.weight[k].argmax(-1)]
        patch_centre = centres[hard]
        # Half a patch, and the half pixel between a centre and its nearest pixel (moved at most ~1 px in s).
        err = np.abs(xy - patch_centre)[vis]
        assert err.max() <= PATCH / 2 + 1.0, err.max()
        np.testing.assert_allclose(t.weight[k].sum(-1), vis.astype(np.float32), atol=1e-5)


def test_soft_target_is_bilinear_between_patch_centres():
    idx, w = corr.soft_patch_target(np.array([[6.5 + 7.0, 6.5 + 3.5]]), (6, 8), PATCH)  # half way right, 1/4 down
    weights = dict(zip(idx[0].tolist(), w[0].tolist()))
    np.testing.assert_allclose([weights[0], weights[1], weights[8], weights[9]], [0.375, 0.375, 0.125, 0.125])


def _direct_loss(logits, index, weight, frames, special, heads):
    """The loss written out pair by pair and point by point, from the [b, h, m, m] logits."""
    b, _, m, _ = logits.shape
    n = m // frames
    total, count = 0.0, 0.0
    for k, (t, s) in enumerate(corr.frame_pairs(frames)):
        for bi in range(b):
            for h in heads:
                block = logits[bi, h, t * n + special:(t + 1) * n, s * n + special:(s + 1) * n]
                log_p = jax.nn.log_softmax(block, axis=-1)
                for q in range(block.shape[0]):
                    total -= sum(float(weight[bi, k, q, j]) * float(log_p[q, index[bi, k, q, j]]) for j in range(4))
                    count += float(weight[bi, k, q].sum())
    return total / count


def _tiny_clip(frames=3):
    cfg = config.tiny()
    seq = scenes.random_sequence(2, frames, (56, 42), span=0.3)
    t = corr.correspondence_targets(seq, cfg.patch_size)
    return cfg, seq, t


def test_cross_entropy_matches_a_direct_computation():
    cfg, seq, t = _tiny_clip()
    n = cfg.tokens_per_frame(42, 56)
    logits = jax.random.normal(jax.random.key(0), (1, cfg.num_heads, 3 * n, 3 * n)) * 2
    index, weight = t.index[None], t.weight[None]
    got = corr.attention_cross_entropy(logits, index, weight, 3, cfg.num_special_tokens, (1,))
    want = _direct_loss(np.asarray(logits), index, weight, 3, cfg.num_special_tokens, (1,))
    np.testing.assert_allclose(float(got), want, rtol=1e-5)


def test_the_tap_reads_the_forwards_own_logits_and_only_in_the_chosen_layers():
    cfg, seq, t = _tiny_clip()
    params = model.init_params(cfg, seed=0)
    images = jnp.asarray(seq.images[None])
    index, weight = jnp.asarray(t.index[None]), jnp.asarray(t.weight[None])
    plain = model.clip_forward(params, images, cfg=cfg)
    tapped = model.clip_forward(params, images, cfg=cfg,
                                attention_tap=corr.attention_tap(index, weight, cfg, 3, (1, 2), (0,)))
    np.testing.assert_allclose(np.asarray(tapped["depth"]), np.asarray(plain["depth"]), rtol=1e-6, atol=1e-6)
    one = [model.clip_forward(params, images, cfg=cfg,
                              attention_tap=corr.attention_tap(index, weight, cfg, 3, (layer,), (0,)))["attention_tap"]
           for layer in (1, 2)]
    np.testing.assert_allclose(float(tapped["attention_tap"]), (float(one[0]) + float(one[1])) / 2, rtol=1e-5)
    assert float(one[0]) != pytest.approx(float(one[1]))   # two layers, two different attentions
    # Near log(P) at random init (almost uniform attention over the 12 patches of frame s), not 0.
    assert 0.5 * np.log(12) < float(one[0]) < 2 * np.log(12)


def test_attention_loss_gradient_matches_a_finite_difference():
    cfg, seq, t = _tiny_clip()
    params = jax.tree_util.tree_map(jnp.asarray, model.init_params(cfg, seed=0))
    images = jnp.asarray(seq.images[None])
    tap = corr.attention_tap(jnp.asarray(t.index[None]), jnp.asarray(t.weight[None]), cfg, 3, (1, 2), (0, 1))

    def loss(kernel):
        p = {**params, "aggregator": {**params["aggregator"], "global_blocks": {
            **params["aggregator"]["global_blocks"],
            "attn": {**params["aggregator"]["global_blocks"]["attn"],
                     "qkv": {**params["aggregator"]["global_blocks"]["attn"]["qkv"], "kernel": kernel}}}}}
        return model.clip_forward(p, images, cfg=cfg, attention_tap=tap)["attention_tap"]

    kernel = params["aggregator"]["global_blocks"]["attn"]["qkv"]["kernel"]
    grad = jax.jit(jax.grad(loss))(kernel)
    assert float(jnp.abs(grad).max()) > 0
    direction = grad / jnp.linalg.norm(grad)
    eps = 0.05
    f = jax.jit(loss)
    finite = (float(f(kernel + eps * direction)) - float(f(kernel - eps * direction))) / (2 * eps)
    analytic = float(jnp.sum(grad * direction))
    np.testing.assert_allclose(finite, analytic, rtol=2e-2)


def test_layer_and_head_choices_are_checked():
    cfg = config.tiny()
    assert corr.chosen_layers(cfg, None) == (cfg.depth // 2,)
    for bad in ((cfg.depth,), (-1,), (1, 1), ()):
        with pytest.raises(ValueError, match="--corr-layers"):
            corr.chosen_layers(cfg, bad)
    with pytest.raises(ValueError, match="--corr-heads"):
        corr.chosen_heads(cfg, (cfg.num_heads,))


@pytest.mark.parametrize("shift", [-2, 1, 3])
def test_offset_features_of_a_rolled_copys_exact_attention_give_the_shift_on_the_torus(shift):
    """Frame 1's patch (r, c) attending only to frame 0's (r, c - shift mod columns): every query, the wrapped
    columns included, agrees on dx = -shift (mod columns), dy = 0; uniform attention gives all zeros."""
    grid, special, frames = (3, 8), 2, 2
    p = grid[0] * grid[1]
    n = special + p
    logits = np.full((1, 2, frames * n, frames * n), -1e9, np.float32)
    rows, cols = np.divmod(np.arange(p), grid[1])
    match = rows * grid[1] + (cols - shift) % grid[1]
    logits[0, :, n + special + np.arange(p), special + match] = 0.0
    f = np.asarray(corr.attention_offset_features(jnp.asarray(logits), frames, special, (0, 1), grid))[0]
    angle = -2 * np.pi * shift / grid[1]
    np.testing.assert_allclose(f, [np.cos(angle), np.sin(angle), 1.0, 0.0], atol=1e-6)
    uniform = corr.attention_offset_features(jnp.zeros((1, 2, frames * n, frames * n)), frames, special, (0,), grid)
    np.testing.assert_allclose(np.asarray(uniform), 0.0, atol=1e-6)


def test_matching_probe_readout_is_trained_and_reported():
    from evict3r_jax.train import matching_probe

    records = matching_probe.run("tiny", steps=2, batch=2, lr=1e-2, size=(56, 42), max_shift=1, degrees=8.0,
                                 held_out_batches=1, every=1, readout=True)
    values = [r["held_out_readout_rotation"] for r in records]
    assert all(np.isfinite(v) for v in values) and values[0] != values[-1]   # its parameters are trained
