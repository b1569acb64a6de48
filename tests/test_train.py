"""Training: the losses against upstream's (goldens made by tests/golden/train/make_loss_goldens.py), the train
step lowers the loss, a resumed run equals an uninterrupted one, the shipped weights load and beat random ones,
the fine-tuning path of the large preset (converted checkpoint, --init, --freeze) at small sizes, and the claim
driver's table and plot."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, model, pretrained
from evict3r_jax.train import cli, correspondence, data, evaluate, losses, trainer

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


@pytest.mark.slow  # heavy; run with -m slow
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
    assert set(result["mean"]) == {"none", "frame0_only", "evict3r@0.5", "evict3r@0.2", "window@0.5", "window@0.2"}
    full, small, anchor = (result["mean"][k] for k in ("none", "evict3r@0.2", "frame0_only"))
    assert full["agreement"] == 0.0 and anchor["peak_cache_bytes"] < small["peak_cache_bytes"] < full["peak_cache_bytes"]
    assert anchor["agreement"] > 0                        # random weights do read their cache
    table = claim.markdown_table(result)
    assert "| evict3r | 0.2 |" in table and "| frame 0 only | 0.167 |" in table


def _upstream_layout_1b_shaped():
    """streamvggt_1b's structure shrunk (DINOv2-register encoder, frame/global blocks, camera, DPT and track heads:
    the same params tree, ranks included) with an upstream-keyed state dict for it: the tiny_dino golden's
    weights and the track_dino golden's track head (tests/golden/, made by the upstream torch code)."""
    import goldens
    from test_track_parity import track_config

    folder = Path(goldens.GOLDEN_DIR) / "track"
    meta = json.loads((folder / "track_dino.json").read_text())
    base_cfg, sd, _, _ = goldens.load(meta["base_model"]["config"])
    sd.update({k[3:]: v for k, v in np.load(folder / "track_dino.npz").items() if k.startswith("sd/")})
    return base_cfg.replace(with_track_head=True, track=track_config(meta["track_head"])), sd


@pytest.mark.slow  # ~100 s, most of it compiling the train step; CI keeps test_a_few_steps_lower_the_loss
def test_fine_tuning_the_large_path_at_a_small_size(tmp_path, monkeypatch):
    """What `evict3r-jax train --preset streamvggt_1b --init ckpt/streamvggt_1b --freeze encoder` does, on a
    config of the 1B preset's structure: convert an upstream-layout state dict, save it as a converted checkpoint,
    start from it, 3 steps with the encoder frozen: the encoder stays bit-identical, what the loss reaches moves."""
    from weights_convert import convert_state_dict, save_checkpoint

    cfg, sd = _upstream_layout_1b_shaped()
    big = config.streamvggt_1b()
    assert (cfg.patch_embed, cfg.with_track_head) == (big.patch_embed, big.with_track_head) == ("dinov2", True)
    assert (jax.tree_util.tree_structure(model.abstract_params(cfg))
            == jax.tree_util.tree_structure(model.abstract_params(big)))
    converted, report = convert_state_dict(sd, cfg)
    assert report.ok and not report.skipped, report.summary()
    save_checkpoint(tmp_path / "ckpt", converted, cfg)
    restored = pretrained.load_params(tmp_path / "ckpt", cfg)                 # what --init reads
    assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(converted), \
        "the converted checkpoint restores to another params tree than the model's"
    monkeypatch.setitem(config.PRESETS, "shrunk_1b", lambda: cfg)

    out = tmp_path / "run"
    result = trainer.train(trainer.TrainOptions(
        preset="shrunk_1b", init=str(tmp_path / "ckpt"), freeze=("encoder",), steps=3, batch=1, frames=2,
        size=(56, 42), lr=1e-3, warmup=0, fit=False, checkpoint_every=3, log_every=1, progress=False,
        out=str(out)))
    assert result["step"] == 3
    logged = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) and r["skipped_steps"] == 0 for r in logged), logged

    start = jax.tree_util.tree_flatten_with_path(converted)[0]
    after = jax.tree_util.tree_leaves(result["params"])
    moved = {}
    for (path, a), b in zip(start, after):
        name = trainer._path_name(path)
        a, b = np.asarray(a), np.asarray(b)
        if name.startswith("aggregator/patch_embed/"):
            np.testing.assert_array_equal(a, b, err_msg=name)     # frozen: bit for bit
        elif not name.startswith("track_head/"):                   # the loss has no track term (upstream's)
            moved[name] = not np.array_equal(a, b)
    assert sum(n.startswith("aggregator/patch_embed/") for n in map(trainer._path_name, (p for p, _ in start))) > 10
    assert all(moved.values()), [n for n, m in moved.items() if not m]


def test_claim_replots_a_finished_run_without_measuring(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from evict3r_jax.train import claim

    def metrics(abs_rel, mib):
        return {"abs_rel": abs_rel, "delta_1.25": 0.7, "ate_pct_path": 10.0 + abs_rel, "acc": 0.5, "comp": 0.5,
                "agreement": 0.0, "peak_cache_bytes": int(mib * 2**20)}

    mean = {"none": metrics(0.30, 2.0), **{f"{p}@{f:g}": metrics(0.30 + f / 10, 2.0 * f)
                                           for p in ("evict3r", "window") for f in (0.5, 0.2)}}
    result = {"sequences": 1, "frames": 8, "size": [112, 84], "fractions": [0.5, 0.2],
              "policies": ["evict3r", "window"], "mean": mean}
    (tmp_path / "claim.json").write_text(json.dumps(result))
    assert claim.main(["--from", str(tmp_path / "claim.json"), "--plot", str(tmp_path / "fig" / "claim.png"),
                       "--out", str(tmp_path / "again")]) == 0
    assert "| window | 0.2 |" in capsys.readouterr().out
    for png in (tmp_path / "fig" / "claim.png", tmp_path / "again" / "claim.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "again" / "claim.md").read_text() == claim.markdown_table(result)
    assert not (tmp_path / "again" / "claim.json").exists()
    with pytest.raises(SystemExit):
        claim.main([])                              # neither --out nor --from


def test_clip_spans_are_drawn_in_their_range_by_the_clip_seed():
    spans = [data.clip_span(data.clip_rng(seed), (0.05, 0.5)) for seed in range(200)]
    assert min(spans) >= 0.05 and max(spans) <= 0.5 and np.median(spans) < 0.275  # log-uniform: below the middle
    assert spans == [data.clip_span(data.clip_rng(seed), (0.05, 0.5)) for seed in range(200)]
    assert data.clip_span(data.clip_rng(3), None) is None
    short = data.training_batch(0, 0, 1, 4, (56, 42), span=(0.02, 0.02))
    long = data.training_batch(0, 0, 1, 4, (56, 42), span=(0.9, 0.9))
    moved = [np.linalg.norm(np.diff(b["pose_enc"][0, :, :7], axis=0), axis=-1).sum() for b in (short, long)]
    assert moved[0] < 0.2 * moved[1], moved  # same scene and path kind, a shorter piece of the path


def test_camera_weight_scales_the_camera_term_only():
    b = data.training_batch(0, 1, 1, 2, (56, 42))
    target = losses.normalise_targets(b["depth"], b["world_points"], b["pose_enc"], b["valid"])
    cfg = config.tiny()
    pred = model.forward(model.init_params(cfg, seed=0), jnp.asarray(b["images"]), cfg=cfg)
    total, terms = losses.streamvggt_loss(pred, target, 1.0, False)
    total5, terms5 = losses.streamvggt_loss(pred, target, 1.0, False, camera_weight=5 * losses.TERM_WEIGHTS["camera"])
    np.testing.assert_allclose(float(terms5["camera"]), 5 * float(terms["camera"]), rtol=1e-6)
    for name in ("depth", "points", "scale"):
        assert float(terms5[name]) == float(terms[name])
    np.testing.assert_allclose(float(total5), float(total) + 4 * float(terms["camera"]), rtol=1e-5)


def test_a_run_saved_before_an_option_existed_resumes_with_its_default(tmp_path):
    opts = trainer.TrainOptions(**TINY, out=str(tmp_path))
    old = opts.to_json()
    del old["span"], old["camera_weight"]  # a run written before these options
    (tmp_path / "options.json").write_text(json.dumps(old))
    trainer.check_options(opts, tmp_path)  # no error: the defaults are what the old run used
    with pytest.raises(ValueError, match="camera_weight"):
        trainer.check_options(trainer.TrainOptions(**TINY, camera_weight=1.0, out=str(tmp_path)), tmp_path)


def test_cli_rejects_a_bad_span(capsys):
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["--span", "0.5,0.1"])
    assert "MIN <= MAX" in capsys.readouterr().err


def test_grow_gives_the_dino_preset_the_conv_weights():
    from evict3r_jax.train import grow

    small = model.init_params(config.small(), seed=1)
    cfg = config.small_dino()
    grown = grow.grow_dino_patch_embed(small, cfg, seed=2)
    assert jax.tree_util.tree_structure(grown) == jax.tree_util.tree_structure(model.abstract_params(cfg))
    encoder = grown["aggregator"]["patch_embed"]
    np.testing.assert_array_equal(encoder["patch_embed"]["proj"]["kernel"],
                                  small["aggregator"]["patch_embed"]["proj"]["kernel"])
    fresh = model.init_params(cfg, seed=2)["aggregator"]["patch_embed"]["blocks"]
    np.testing.assert_allclose(encoder["blocks"]["ls1"]["gamma"], 0.01 * fresh["ls1"]["gamma"])
    for name in ("frame_blocks", "global_blocks"):
        for a, b in zip(jax.tree_util.tree_leaves(grown["aggregator"][name]),
                        jax.tree_util.tree_leaves(small["aggregator"][name])):
            np.testing.assert_array_equal(a, b)
    for head in ("camera_head", "depth_head", "point_head"):
        for a, b in zip(jax.tree_util.tree_leaves(grown[head]), jax.tree_util.tree_leaves(small[head])):
            np.testing.assert_array_equal(a, b)
    out = model.forward(grown, jnp.zeros((1, 2, 42, 56, 3)), cfg=cfg)
    assert np.isfinite(np.asarray(out["depth"])).all()
    with pytest.raises(ValueError, match="DINOv2"):
        grow.grow_dino_patch_embed(small, config.small())


def test_matching_probe_pairs_are_rolled_copies_with_the_matching_turn():
    from evict3r_jax import geometry
    from evict3r_jax.train import matching_probe

    images, enc = matching_probe.rolled_pair(11, 2, (56, 42), 14, 8.0)
    np.testing.assert_array_equal(images[1], np.roll(images[0], 28, axis=1))
    extrinsics, intrinsics = geometry.pose_encoding_to_extri_intri(jnp.asarray(enc), (42, 56))
    np.testing.assert_allclose(np.asarray(extrinsics[0]), np.eye(3, 4), atol=1e-6)
    turn = np.asarray(extrinsics[1, :, :3])
    np.testing.assert_allclose(np.degrees(np.arctan2(turn[0, 2], turn[0, 0])), 16.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(intrinsics[1]), np.asarray(intrinsics[0]), rtol=1e-6)
    _, still = matching_probe.rolled_pair(11, 0, (56, 42), 14, 8.0)
    np.testing.assert_allclose(still[1], still[0], atol=1e-7)   # no roll: both frames the identity


def test_matching_probe_runs_and_reports_against_the_constant_prediction(capsys):
    from evict3r_jax.train import matching_probe

    records = matching_probe.run("tiny", steps=2, batch=2, lr=1e-3, size=(56, 42), max_shift=2, degrees=8.0,
                                 held_out_batches=1, every=1)
    assert [r["step"] for r in records] == [0, 1, 2]
    assert all(np.isfinite(r["held_out_rotation"]) and r["constant"] > 0 for r in records)
    assert records[0]["image_dependence"] > 0     # random weights do look at the images
    lines = capsys.readouterr().out.strip().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [0, 1, 2]
    _, target = matching_probe.probe_batch(0, 4, (56, 42), 14, 2, 8.0, held_out=True)
    assert float(matching_probe.rotation_loss(jnp.asarray(target), jnp.asarray(target))) == 0.0
    with pytest.raises(ValueError, match="--shift"):
        matching_probe.run("tiny", 1, 1, 1e-3, (56, 42), 4, 8.0, 1, 1)


def test_matching_probe_with_the_correspondence_loss_lowers_it():
    """--corr-weight: the attention's cross-entropy against the rolled copy's known correspondence, on the
    held-out pairs, falls within a few steps (and is measured, not trained, without the weight)."""
    from evict3r_jax.train import matching_probe

    records = matching_probe.run("tiny", steps=4, batch=2, lr=3e-3, size=(56, 42), max_shift=1, degrees=8.0,
                                 held_out_batches=1, every=4, corr_weight=1.0, corr_layers=[0, 1])
    first, last = records[0]["held_out_correspondence"], records[-1]["held_out_correspondence"]
    assert np.isfinite([first, last]).all() and 0 < last < first, records
    with pytest.raises(ValueError, match="--corr-layers"):
        matching_probe.run("tiny", 1, 1, 1e-3, (56, 42), 1, 8.0, 1, 1, corr_layers=[99])


def test_correspondence_loss_in_the_trainer_adds_its_term_and_is_trained(tmp_path, capsys):
    """--corr-weight W: the total is the plain loss plus W times the attention cross-entropy, logged as the
    ``correspondence`` term, and a few steps lower that term; bad layers are refused before anything is written."""
    cfg = config.tiny()
    batch = data.training_batch(0, 0, 1, 3, (56, 42), patch=cfg.patch_size)
    assert batch["corr_index"].shape == (1, 3, 12, 4)          # 3 frame pairs, 12 patches, 2x2 soft target
    params = jax.tree_util.tree_map(jnp.asarray, model.init_params(cfg, seed=0))
    plain, plain_terms = trainer.loss_fn(params, batch, cfg, 1.0)
    corr = correspondence.attention_loss(cfg, 2.0, (0, 1))
    total, terms = trainer.loss_fn(params, batch, cfg, 1.0, corr=corr)
    assert 0.5 * np.log(12) < float(terms["correspondence"]) / 2.0 < 2 * np.log(12)   # near uniform at init
    np.testing.assert_allclose(float(total), float(plain) + float(terms["correspondence"]), rtol=1e-5)

    opts = trainer.TrainOptions(**{**TINY, "corr_weight": 2.0, "corr_layers": (0, 1)})
    optimizer, step = trainer.compiled_step(cfg, opts)
    state = optimizer.init(params)
    history = []
    for _ in range(8):
        params, state, metrics = step(params, state, batch)
        history.append(float(metrics["correspondence"]))
    assert history[-1] < 0.96 * history[0] and all(np.diff(history) < 0), history
    assert trainer.step_memory(opts)["batch_bytes"] > trainer.step_memory(
        trainer.TrainOptions(**TINY))["batch_bytes"]                                   # the targets are in the batch

    code = cli.main(["--preset", "tiny", "--steps", "1", "--corr-weight", "1", "--corr-layers", "7",
                     "--out", str(tmp_path / "r"), "--no-progress"])
    assert code == 2 and "--corr-layers [7]" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
