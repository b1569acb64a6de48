"""weights_convert: the real 1797-key layout, refusals that list every offender, orbax and file round trips."""

import ast
import os

import jax
import numpy as np
import pytest

import goldens
from evict3r_jax import config, model
from weights_convert import ConversionError, convert_state_dict, load_checkpoint, load_torch_state_dict, save_checkpoint
from weights_convert.convert import plan


def real_layout():
    shapes = {}
    with open(os.path.join(goldens.GOLDEN_DIR, "streamvggt_state_dict.tsv")) as f:
        for line in f:
            if not line.startswith("#"):
                key, shape, _ = line.rstrip("\n").split("\t")
                shapes[key] = ast.literal_eval(shape)
    return shapes


def test_real_checkpoint_layout_maps_completely_without_allocating():
    shapes = real_layout()
    assert len(shapes) == 1797
    target = model.abstract_params(config.streamvggt_1b())
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(target))
    report, placements = plan(shapes, target)
    assert report.ok, report.summary()
    assert report.mapped == 1797 and not report.skipped
    assert sum(k.startswith("track_head.") for k, *_ in placements) == 394
    assert model.count_params(target) == 1_256_537_516
    assert model.count_params(target["track_head"]) == 65_941_396


def test_real_layout_without_the_track_head_loads_into_a_config_without_it_and_not_the_other_way():
    shapes = real_layout()
    no_track = {k: v for k, v in shapes.items() if not k.startswith("track_head.")}
    report, _ = plan(no_track, model.abstract_params(config.streamvggt_1b().replace(with_track_head=False)))
    assert report.ok and report.mapped == 1403, report.summary()
    report, _ = plan(no_track, model.abstract_params(config.streamvggt_1b()))
    assert not report.ok and len(report.unfilled) > 0
    assert any(u.startswith("track_head/tracker/updateformer/time_blocks/attn/in_proj/kernel")
               for u in report.unfilled)


@pytest.fixture(scope="module")
def tiny_sd():
    cfg, sd, _, _ = goldens.load("tiny_conv")
    return cfg, sd


def test_refuses_and_lists_every_offender(tiny_sd):
    cfg, sd = tiny_sd
    bad = dict(sd)
    bad["aggregator.bogus.weight"] = np.zeros(3)
    bad["camera_head.extra"] = np.zeros(3)
    del bad["depth_head.norm.weight"]
    del bad["aggregator.frame_blocks.2.mlp.fc1.weight"]
    bad["point_head.projects.0.weight"] = np.zeros((1, 2, 3, 4))
    with pytest.raises(ConversionError) as err:
        convert_state_dict(bad, cfg)
    msg = str(err.value)
    for needle in ["aggregator.bogus.weight", "camera_head.extra", "depth_head/norm/scale",
                   "aggregator/frame_blocks/mlp/fc1/kernel layers [2]", "point_head.projects.0.weight: (1, 2, 3, 4)"]:
        assert needle in msg, needle


def test_refuses_a_checkpoint_of_another_config(tiny_sd):
    _, sd = tiny_sd
    with pytest.raises(ConversionError, match="shape mismatches [1-9]"):
        convert_state_dict(sd, config.tiny().replace(embed_dim=64))
    with pytest.raises(ConversionError, match="layer 3 >= depth 3"):
        convert_state_dict(sd, config.tiny().replace(depth=3, dpt_layers=(0, 1, 2, 2)))


def test_track_head_keys_are_refused_by_a_config_without_the_track_head(tiny_sd):
    cfg, sd = tiny_sd
    with pytest.raises(ConversionError, match="track_head.tracker.fmap_norm.weight -> track_head/tracker/fmap_norm"):
        convert_state_dict({**sd, "track_head.tracker.fmap_norm.weight": np.ones(128)}, cfg)


def test_one_missing_tracker_block_layer_is_refused():
    shapes = real_layout()
    del shapes["track_head.tracker.updateformer.space_virtual2point_blocks.3.cross_attn.in_proj_weight"]
    report, _ = plan(shapes, model.abstract_params(config.streamvggt_1b()))
    assert not report.ok
    assert "track_head/tracker/updateformer/space_virtual2point_blocks/cross_attn/in_proj/kernel layers [3]" \
        in report.unfilled


def test_orbax_round_trip_restores_against_abstract_target(tmp_path, tiny_sd):
    cfg, sd = tiny_sd
    params, _ = convert_state_dict(sd, cfg)
    save_checkpoint(tmp_path / "ckpt", params, cfg)
    restored, cfg2 = load_checkpoint(tmp_path / "ckpt")
    assert cfg2 == cfg
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert all(x.sharding.device_set == {jax.devices()[0]} for x in jax.tree_util.tree_leaves(restored))


def test_checkpoint_in_parts_round_trips_and_older_single_item_ones_still_load(tmp_path, tiny_sd):
    """Saved in parts (bounded orbax staging): many small parts restore the same tree; a checkpoint of the
    earlier single-item layout loads too; a parts list that misses a leaf is refused by name."""
    import json

    import orbax.checkpoint as ocp

    from weights_convert import checkpoint

    cfg, sd = tiny_sd
    params, _ = convert_state_dict(sd, cfg)
    save_checkpoint(tmp_path / "parts", params, cfg, part_bytes=4096)
    parts = json.loads((tmp_path / "parts" / checkpoint.PARTS_FILE).read_text())["parts"]
    assert len(parts) > 3 and sum(map(len, parts)) == len(jax.tree_util.tree_leaves(params))
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as ckpt:
        ckpt.save(legacy / checkpoint.PARAMS_DIR, args=ocp.args.StandardSave(params))
    (legacy / checkpoint.CONFIG_FILE).write_text(json.dumps(checkpoint.config_to_dict(cfg)))
    for directory in (tmp_path / "parts", legacy):
        restored, cfg2 = load_checkpoint(directory)
        assert cfg2 == cfg
        assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(params)  # int keys stay ints
        for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(restored)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    dropped = parts[0].pop(0)
    (tmp_path / "parts" / checkpoint.PARTS_FILE).write_text(json.dumps({"parts": parts}))
    with pytest.raises(checkpoint.CheckpointDamaged, match=f"{checkpoint.PARTS_FILE} is truncated"):
        load_checkpoint(tmp_path / "parts")   # its size no longer matches the manifest written with it
    (tmp_path / "parts" / checkpoint.FILES_MANIFEST).unlink()   # as a checkpoint written before manifests
    with pytest.raises(ValueError, match="missing .*" + ".".join(map(str, dropped))):
        load_checkpoint(tmp_path / "parts")


def test_checkpoints_with_the_stacked_camera_trunk_still_load(tmp_path, tiny_sd):
    """Params saved before the camera trunk got one parameter set per block (its blocks stacked on a leading
    axis) load into today's layout, block by block the same arrays: orbax single item, orbax parts, npz."""
    import json

    import orbax.checkpoint as ocp

    from evict3r_jax import pretrained
    from weights_convert import checkpoint

    cfg, sd = tiny_sd
    params, _ = convert_state_dict(sd, cfg)
    params = jax.tree_util.tree_map(np.asarray, params)
    trunk = params["camera_head"]["trunk"]
    assert sorted(trunk) == list(range(cfg.camera_trunk_depth))
    stacked = {**params, "camera_head": {**params["camera_head"],
                                         "trunk": jax.tree_util.tree_map(lambda *b: np.stack(b), *trunk.values())}}
    single = tmp_path / "single"
    single.mkdir()
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as ckpt:
        ckpt.save(single / checkpoint.PARAMS_DIR, args=ocp.args.StandardSave(stacked))
    (single / checkpoint.CONFIG_FILE).write_text(json.dumps(checkpoint.config_to_dict(cfg)))
    # In parts: save_checkpoint writes whatever tree it is given, so a stacked tree gives the old parts layout.
    save_checkpoint(tmp_path / "parts", stacked, cfg, part_bytes=4096)
    npz = pretrained.save_params_npz(tmp_path / "stacked.npz", stacked)
    loaded = [load_checkpoint(single)[0], load_checkpoint(tmp_path / "parts")[0], pretrained.load_params(npz, cfg)]
    for restored in loaded:
        assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(params)
        for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(restored)):
            np.testing.assert_array_equal(a, np.asarray(b))
    # Today's layout passes through the upgrade unchanged.
    flat = {tuple(k.key for k in p): v for p, v in jax.tree_util.tree_flatten_with_path(params)[0]}
    assert model.split_stacked_camera_trunk(flat).keys() == flat.keys()


def test_pth_and_safetensors_files_load_to_the_same_params(tmp_path, tiny_sd):
    torch = pytest.importorskip("torch")
    from safetensors.numpy import save_file

    cfg, sd = tiny_sd
    torch.save({k: torch.from_numpy(v) for k, v in sd.items()}, tmp_path / "ckpt.pth")
    save_file(sd, str(tmp_path / "ckpt.safetensors"))
    a, _ = convert_state_dict(load_torch_state_dict(tmp_path / "ckpt.pth"), cfg)
    b, _ = convert_state_dict(load_torch_state_dict(tmp_path / "ckpt.safetensors"), cfg)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_torch_state_dict(tmp_path / "missing.pth")


def test_conversion_releases_the_mapped_file_and_moves_leaf_by_leaf(tmp_path):
    """The memory bound of converting on the fly: a converted tensor's pages of the memory-mapped .pth are given
    back, a tensor with memory of its own is left alone, and to_device empties the host tree as it copies."""
    import jax
    import torch

    from weights_convert.convert import file_backed_mappings, load_torch_state_dict, release_source_pages, to_device

    def resident_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    torch.save({"w": torch.randn(4096, 4096)}, tmp_path / "big.pth")  # 64 MiB
    mapped = load_torch_state_dict(tmp_path / "big.pth")["w"]
    float(mapped.sum())                                                 # touch every page
    before = resident_mb()
    release_source_pages(mapped, file_backed_mappings())
    assert before - resident_mb() > 48
    assert float(mapped[0, 0]) == float(torch.load(tmp_path / "big.pth")["w"][0, 0])  # still readable
    own = torch.ones(1024, 1024)
    release_source_pages(own, file_backed_mappings())
    assert float(own.sum()) == 1024 * 1024
    host = {"a": {"b": np.arange(6, dtype=np.float32)}, "c": np.ones(3, np.float32)}
    device = to_device(host)
    assert host == {} and isinstance(device["a"]["b"], jax.Array)
    np.testing.assert_array_equal(np.asarray(device["a"]["b"]), np.arange(6))
