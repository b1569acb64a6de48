"""Orbax checkpoint directories: the params tree plus the config it belongs to."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import orbax.checkpoint as ocp

from evict3r_jax.config import DinoConfig, ModelConfig

CONFIG_FILE = "evict3r_config.json"
PARAMS_DIR = "params"
# Orbax stages at most this many GB of host copies at a time when saving or restoring (its default is 96).
# Measured on a random streamvggt_1b (4.68 GiB): restoring peaked at 1.36x the parameters with the default
# asynchronous checkpointer and 1.27x (in half the time) with this synchronous one; saving is unchanged.
CONCURRENT_GB = 1


def _checkpointer() -> ocp.Checkpointer:
    """A synchronous orbax checkpointer with bounded staging (see CONCURRENT_GB)."""
    return ocp.Checkpointer(ocp.StandardCheckpointHandler(save_concurrent_gb=CONCURRENT_GB,
                                                          restore_concurrent_gb=CONCURRENT_GB))


def config_to_dict(cfg: ModelConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict) -> ModelConfig:
    d = dict(d)
    if d.get("dino") is not None:
        d["dino"] = DinoConfig(**d["dino"])
    for k in ("dpt_out_channels", "dpt_layers"):
        d[k] = tuple(d[k])
    return ModelConfig(**d)


# Orbax stages a host copy of everything one save call writes, whatever save_concurrent_gb says: the params are
# written in parts of at most this many bytes, one save call each, so staging is bounded by a part, not the model.
# Measured on 1 GiB of arrays: one save peaked at +0.75 GiB over the arrays, parts of 256 MiB at +0.25 GiB.
PART_BYTES = 256 * 2**20
PARTS_FILE = "params_parts.json"  # the leaves of each part (absent in single-part checkpoints of older versions)


def _leaf_paths(tree: dict) -> dict[tuple, object]:
    """{(key, key, ...): leaf} of a tree of nested dicts (keys keep their type: some are ints)."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if not all(isinstance(k, jax.tree_util.DictKey) for k in path):
            raise TypeError(f"params must be nested dicts of arrays, found {jax.tree_util.keystr(path)}")
        flat[tuple(k.key for k in path)] = leaf
    return flat


def _nest(flat: dict[tuple, object]) -> dict:
    tree: dict = {}
    for path, leaf in flat.items():
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = leaf
    return tree


def _parts(flat: dict[tuple, object], part_bytes: int) -> list[list[tuple]]:
    """Leaf paths in order, cut into runs of at most part_bytes (a larger leaf is a part of its own)."""
    parts, current, size = [], [], 0
    for name, leaf in flat.items():
        nbytes = leaf.size * leaf.dtype.itemsize
        if current and size + nbytes > part_bytes:
            parts.append(current)
            current, size = [], 0
        current.append(name)
        size += nbytes
    if current:
        parts.append(current)
    return parts


def save_checkpoint(directory: str | os.PathLike, params: dict, cfg: ModelConfig,
                    part_bytes: int = PART_BYTES) -> str:
    """Write params (in parts of at most ``part_bytes``, see PART_BYTES) and cfg into ``directory``."""
    directory = os.path.abspath(os.fspath(directory))
    os.makedirs(directory, exist_ok=True)
    flat = _leaf_paths(params)
    parts = _parts(flat, part_bytes)
    with _checkpointer() as ckpt:
        for i, names in enumerate(parts):
            ckpt.save(os.path.join(directory, PARAMS_DIR, f"part_{i:03d}"),
                      args=ocp.args.StandardSave(_nest({n: flat[n] for n in names})), force=True)
    with open(os.path.join(directory, PARTS_FILE), "w") as f:
        json.dump({"parts": [[list(path) for path in names] for names in parts]}, f)
    with open(os.path.join(directory, CONFIG_FILE), "w") as f:
        json.dump(config_to_dict(cfg), f, indent=2)
    return directory


def load_checkpoint(directory: str | os.PathLike, sharding: jax.sharding.Sharding | None = None):
    """(params, cfg) restored against the abstract params tree of the stored config.

    Every leaf is restored with an explicit sharding (default: replicated on the first device).
    """
    from evict3r_jax.model import abstract_params, split_stacked_camera_trunk, stacked_camera_trunk_paths

    directory = os.path.abspath(os.fspath(directory))
    cfg_path = os.path.join(directory, CONFIG_FILE)
    if not os.path.exists(cfg_path):
        raise FileNotFoundError(f"{directory} is not an evict3r-jax checkpoint (no {CONFIG_FILE})")
    with open(cfg_path) as f:
        cfg = config_from_dict(json.load(f))
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding),
                                    abstract_params(cfg))
    parts_path = os.path.join(directory, PARTS_FILE)
    wanted = _leaf_paths(target)
    # Checkpoints written before the camera trunk got one parameter set per block hold it stacked: restored in
    # that layout, then split (model.split_stacked_camera_trunk).
    legacy = stacked_camera_trunk_paths(wanted)
    with _checkpointer() as ckpt:
        if not os.path.exists(parts_path):  # one orbax item (checkpoints written before the parts)
            item = os.path.join(directory, PARAMS_DIR)
            try:
                return ckpt.restore(item, args=ocp.args.StandardRestore(target)), cfg
            except (ValueError, KeyError, TypeError):
                if legacy == wanted:
                    raise
                stacked = ckpt.restore(item, args=ocp.args.StandardRestore(_nest(legacy)))
                return _nest(split_stacked_camera_trunk(_leaf_paths(stacked))), cfg
        with open(parts_path) as f:
            parts = [[tuple(path) for path in names] for names in json.load(f)["parts"]]
        stored = {path for names in parts for path in names}
        expected = legacy if stored == set(legacy) else wanted
        if stored != set(expected):
            show = lambda paths: sorted(".".join(map(str, p)) for p in paths)[:5]  # noqa: E731
            raise ValueError(f"{directory}: its parts do not hold the params of its config "
                             f"(missing {show(set(wanted) - stored)}, extra {show(stored - set(wanted))})")
        restored = {}
        for i, names in enumerate(parts):
            part = ckpt.restore(os.path.join(directory, PARAMS_DIR, f"part_{i:03d}"),
                                args=ocp.args.StandardRestore(_nest({n: expected[n] for n in names})))
            restored.update(_leaf_paths(part))
    restored = split_stacked_camera_trunk(restored)
    return _nest({n: restored[n] for n in wanted}), cfg
