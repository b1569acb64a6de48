"""Streaming invariants that need no torch: one compilation per stream, stream == clip, bounded camera cache."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import cache, config, model, stream
from goldens import rel_err
from lively import lively_params


@pytest.fixture(scope="module")
def tiny():
    cfg = config.tiny()
    return cfg, lively_params(cfg, seed=3)


def frames(n, hw=(42, 56), seed=0):
    return np.random.default_rng(seed).random((n, *hw, 3), dtype=np.float32)


def test_step_compiles_once_over_8_frames(tiny):
    cfg, params = tiny
    step_fn = stream.make_step(cfg)
    state = stream.init_state(cfg, (42, 56), capacity_frames=8)
    for i, f in enumerate(frames(8)):
        out, state = step_fn(params, state, jnp.asarray(f))
        assert int(out["stats"]["frame_index"]) == i
    assert step_fn._cache_size() == 1


@pytest.mark.parametrize("camera_mode", ["per_iteration", "upstream"])
def test_streaming_equals_clip_forward(tiny, camera_mode):
    cfg, params = tiny
    x = frames(4)
    clip = model.forward(params, x[None], cfg=cfg)
    outs = list(stream.run_stream(params, cfg, x, capacity_frames=4, camera_mode=camera_mode))
    for key in ["depth", "depth_conf", "world_points", "world_points_conf"]:
        assert rel_err(np.stack([o[key] for o in outs]), clip[key][0]) < 1e-4, key
    pose = np.stack([o["pose_enc"] for o in outs])
    if camera_mode == "per_iteration":
        assert rel_err(pose, clip["pose_enc"][0]) < 1e-4
    else:  # upstream's cross-iteration camera cache is a different function (spec C.5)
        assert rel_err(pose, clip["pose_enc"][0]) > 1e-3


def test_camera_cache_keeps_frame_0_and_drops_the_oldest(tiny):
    cfg, params = tiny
    step_fn = stream.make_step(cfg)
    state = stream.init_state(cfg, (42, 56), capacity_frames=6, camera_capacity_frames=3)
    dropped = []
    for f in frames(6):
        out, state = step_fn(params, state, jnp.asarray(f))
        dropped.append(int(out["stats"]["camera_dropped_frame"]))
        assert int(out["stats"]["camera_valid_tokens"]) <= 3 * cfg.camera_iterations
    assert dropped == [-1, -1, -1, 1, 2, 3]
    kept = sorted(set(np.asarray(state.camera.frame_id).tolist()))
    assert kept == [0, 4, 5]


def test_cache_layout_and_overflow_reported(tiny):
    cfg, params = tiny
    step_fn = stream.make_step(cfg)
    state = stream.init_state(cfg, (42, 56), capacity_frames=2)
    P = cfg.tokens_per_frame(42, 56)
    assert state.kv.k.shape == (cfg.depth, cfg.num_heads, 2 * P, cfg.head_dim)
    for f in frames(2):
        out, state = step_fn(params, state, jnp.asarray(f))
    assert not bool(out["stats"]["overflow"].any())
    assert np.asarray(out["stats"]["valid_tokens"]).tolist() == [2 * P] * cfg.depth
    out, _ = step_fn(params, state, jnp.asarray(frames(1)[0]))
    assert bool(out["stats"]["overflow"].all())


def test_run_stream_rejects_bad_frames(tiny):
    cfg, params = tiny
    mixed = [frames(1)[0], frames(1, hw=(56, 56))[0]]
    with pytest.raises(ValueError, match="frame 1 has shape"):
        list(stream.run_stream(params, cfg, mixed, capacity_frames=4))
    with pytest.raises(ValueError, match="evicts nothing"):
        list(stream.run_stream(params, cfg, frames(2), capacity_frames=1))
    with pytest.raises(ValueError, match="multiples of 14"):
        stream.init_state(cfg, (40, 56), capacity_frames=2)


def test_attention_kernels_give_the_blocked_step(tiny):
    """The CPU C++ kernel and the GPU/TPU Pallas kernel (interpret mode here) keep the same tokens and outputs."""
    from evict3r_jax.budgets import Budget

    cfg, params = tiny
    results = {}
    for attention in ("blocked", "cpu", "flash"):
        state = stream.init_state(cfg, (42, 56), policy="evict3r", budget=Budget.tokens(20))
        step_fn = stream.make_step(cfg, policy="evict3r", attention=attention)
        depths = []
        for f in frames(3):
            out, state = step_fn(params, state, jnp.asarray(f))
            depths.append(np.asarray(out["depth"]))
        assert int(np.asarray(out["stats"]["evicted"]).sum()) > 0  # eviction ran, so the statistic mattered
        results[attention] = (np.stack(depths), np.asarray(state.kv.valid))
    for kernel in ("cpu", "flash"):
        assert rel_err(results[kernel][0], results["blocked"][0]) < 1e-5
        np.testing.assert_array_equal(results[kernel][1], results["blocked"][1])
    with pytest.raises(ValueError, match="attention kernel"):
        cache.cache_attention_fn("nope")


def test_bf16_step_runs_on_every_attention_kernel(tiny):
    """The bf16 mode (a cache of uint16 bits) through each attention form: the blocked XLA one, the CPU kernel
    and the Pallas kernel (interpret mode here; the GPU path). bf16 arithmetic differs between them, so they are
    compared to the float32 step, within bf16 accuracy."""
    from evict3r_jax import model

    cfg, params = tiny
    params16 = model.cast_params(params, jnp.bfloat16)
    x = [jnp.asarray(f) for f in frames(3)]
    reference = [np.asarray(o["depth"]) for o in stream.run_stream(params, cfg, x, capacity_frames=3)]
    for attention in ("blocked", "cpu", "flash"):
        state = stream.init_state(cfg, (42, 56), 3, dtype=jnp.bfloat16)
        step_fn = stream.make_step(cfg, attention=attention)
        depths = []
        for f in x:
            out, state = step_fn(params16, state, f)
            depths.append(np.asarray(out["depth"]))
        assert rel_err(np.stack(depths), np.stack(reference)) < 5e-2, attention


def test_bf16_cache_is_stored_as_bits_and_survives_a_resume_point(tmp_path):
    """A bf16 KV cache keeps uint16 bits (XLA CPU has no in-place bf16 scatter); the value dtype is still bf16,
    the written slots decode to the bf16-rounded keys, and a resume point restores the bits exactly."""
    from evict3r_jax.runner import resume

    cfg = config.tiny()
    params = model.cast_params(model.init_params(cfg, 0), jnp.bfloat16)
    init = lambda: stream.init_state(cfg, (28, 42), 3, dtype=jnp.bfloat16)  # noqa: E731
    state = init()
    assert state.kv.k.dtype == jnp.uint16 and state.kv.dtype == jnp.bfloat16
    step = stream.make_step(cfg)
    frames = np.random.default_rng(0).random((2, 28, 42, 3), dtype=np.float32)
    for f in frames:
        _, state = step(params, state, jnp.asarray(f))
    keys = np.asarray(cache.from_storage(state.kv.k), np.float32)
    valid = np.asarray(state.kv.valid)
    assert np.isfinite(keys).all() and np.abs(keys[0][:, valid[0]]).max() > 0
    assert not np.abs(keys[0][:, ~valid[0]]).any()  # free slots stay zero
    point = resume.save_point(tmp_path, state, {"frames_done": 2})
    back = resume.load_state(point, jax.eval_shape(init))
    np.testing.assert_array_equal(np.asarray(back.kv.k), np.asarray(state.kv.k))
