"""Training: the losses against upstream's (goldens made by tests/golden/train/make_loss_goldens.py), the train
step lowers the loss, a resumed run equals an uninterrupted one, and the shipped weights load and beat random ones."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, model, pretrained
from evict3r_jax.train import cli, data, evaluate, losses, trainer

GOLDEN = Path(__file__).parent / "golden" / "train" / "losses.npz"
# One set of options for every training test, so that they share one compilation.
TINY = dict(preset="tiny", steps=10, batch=1, frames=3, size=(56, 42), lr=2e-3, warmup=0, min_lr_ratio=0.5,
            freeze=("encoder",), progress=False, log_every=1)


def _golden_loss(g):
    def total(pose, depth, points, depth_conf, points_conf):
        pred = dict(pose_enc=pose, depth=depth, depth_conf=depth_conf, world_points=points,
                    world_points_conf=points_conf)
        target = dict(pose_enc=g["gt_pose"], depth=g["gt_depth"], world_points=g["gt_points"], valid=g["valid"])
        return losses.streamvggt_loss(pred, target)

    return total


def test_losses_match_upstream_values_and_gradients():
    g = {k: v for k, v in np.load(GOLDEN).items()}
    with jax.enable_x64(True):
        x = {k: jnp.asarray(v, jnp.float64 if v.dtype.kind == "f" else None) for k, v in g.items()}
        args = [x[k] for k in ("pred_pose", "pred_depth", "pred_points", "depth_conf",
                                                  "points_conf")]
        (total, terms), grads = jax.jit(jax.value_and_grad(_golden_loss(x), argnums=range(5), has_aux=True))(*args)
        np.testing.assert_allclose(float(total), g["value_total"], rtol=1e-6)
        for name in ("camera", "depth", "points"):
            np.testing.assert_allclose(float(terms[name]), g[f"value_{name}"], rtol=1e-6)
        for name, grad in zip(("pred_pose", "pred_depth", "pred_points", "depth_conf", "points_conf"), grads):
            ref = g[f"grad_{name}"]
            assert np.abs(np.asarray(grad) - ref).max() <= 1e-5 * np.abs(ref).max(), name
        valid = x["valid"][:, 0]
        dense = jax.jit(losses.dense_loss)
        np.testing.assert_allclose(float(dense(args[2][:, 0], x["gt_points"][:, 0], args[4][:, 0], valid)),
                                   g["value_points_frame0"], rtol=1e-6)
        np.testing.assert_allclose(float(dense(args[1][:, 0, ..., None], x["gt_depth"][:, 0, ..., None],
                                               args[3][:, 0], valid)), g["value_depth_frame0"], rtol=1e-6)
        np.testing.assert_allclose(float(losses.camera_loss(args[0], x["gt_pose"])), g["value_camera_only"], rtol=1e-9)


def test_loss_is_zero_gradient_safe_on_a_flat_prediction():
    # A constant prediction has zero cross products; torch's norm has a zero gradient there, ours must too.
    b = data.training_batch(0, 0, 1, 2, (28, 28))
    pred = dict(pose_enc=jnp.zeros((1, 2, 9)), depth=jnp.ones((1, 2, 28, 28)), depth_conf=jnp.ones((1, 2, 28, 28)),
                world_points=jnp.ones((1, 2, 28, 28, 3)), world_points_conf=jnp.ones((1, 2, 28, 28)))
    target = losses.normalise_targets(b["depth"], b["world_points"], b["pose_enc"], b["valid"])
    grads = jax.jit(jax.grad(lambda p: losses.streamvggt_loss(p, target)[0]))(pred)
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(grads))


def test_a_few_steps_lower_the_loss():
    opts = trainer.TrainOptions(**TINY)
    cfg = config.preset(opts.preset)
    optimizer, step = trainer.compiled_step(cfg, opts)
    params = jax.tree_util.tree_map(jnp.asarray, model.init_params(cfg, seed=0))
    state = optimizer.init(params)
    batch = data.training_batch(0, 0, 1, 3, (56, 42))
    history = []
    for _ in range(10):
        params, state, metrics = step(params, state, batch)
        history.append(float(metrics["loss"]))  # the loss before this step's update
    assert np.isfinite(history).all() and history[-1] < 0.8 * history[0], history


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    def run(out, **kw):
        return trainer.train(trainer.TrainOptions(**TINY, checkpoint_every=2, out=str(tmp_path / out), **kw))

    straight = run("a", stop_at=5)
    # "Killed" during step 4: the checkpoint at 2 is the last; steps 3-5 must come out the same after resuming.
    run("b", stop_at=2)
    with (tmp_path / "b" / "metrics.jsonl").open("a") as log:  # a line the killed run wrote past its checkpoint
        log.write(json.dumps({"step": 3, "loss": -1.0}) + "\n")
    resumed = run("b", stop_at=5)
    assert resumed["step"] == 5
    for a, b in zip(jax.tree_util.tree_leaves(straight["params"]), jax.tree_util.tree_leaves(resumed["params"])):
        np.testing.assert_array_equal(a, b)
    logged = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == [1, 2, 3, 4, 5] and all(r["loss"] > 0 for r in logged)
    init = model.init_params(config.tiny(), seed=0)
    frozen = resumed["params"]["aggregator"]["patch_embed"]["proj"]["kernel"]
    np.testing.assert_array_equal(frozen, init["aggregator"]["patch_embed"]["proj"]["kernel"])
    assert not np.array_equal(resumed["params"]["depth_head"]["norm"]["scale"], init["depth_head"]["norm"]["scale"])
    with pytest.raises(ValueError, match="other options"):
        trainer.train(trainer.TrainOptions(**{**TINY, "lr": 1e-3}, out=str(tmp_path / "b")))


def test_cli_rejects_an_unknown_freeze_group(tmp_path, capsys):
    code = cli.main(["--preset", "tiny", "--steps", "1", "--freeze", "nonexistent", "--out", str(tmp_path),
                     "--no-progress"])
    assert code == 2 and "match no parameter" in capsys.readouterr().err


def test_shipped_weights_load_and_beat_random_weights_on_the_example():
    cfg, params = pretrained.load_pretrained()
    info = pretrained.pretrained_info()
    size = tuple(info["size"])
    trained = evaluate.evaluate_example(params, cfg, size, n_frames=8)
    random = evaluate.evaluate_example(model.init_params(cfg, seed=0), cfg, size, n_frames=8)
    assert trained["abs_rel"] < 0.6 * random["abs_rel"], (trained, random)
    assert trained["delta_1.25"] > random["delta_1.25"] + 0.2, (trained, random)


@pytest.mark.slow
def test_claim_table_runs_every_policy_at_a_tiny_size():
    from evict3r_jax.train import claim

    cfg = config.tiny()
    result = claim.run_claim(model.init_params(cfg, seed=0), cfg, n_sequences=1, n_frames=6, size=(56, 42),
                             policies=("evict3r", "window"), fractions=(0.5, 0.2), log=lambda _: None)
    assert set(result["mean"]) == {"none", "evict3r@0.5", "evict3r@0.2", "window@0.5", "window@0.2"}
    full, small = result["mean"]["none"], result["mean"]["evict3r@0.2"]
    assert full["agreement"] == 0.0 and small["peak_cache_bytes"] < full["peak_cache_bytes"]
    assert "| evict3r | 0.2 |" in claim.markdown_table(result)
