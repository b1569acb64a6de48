"""Orbax checkpoint directories: the params tree plus the config it belongs to."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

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


FILES_MANIFEST = "files.json"  # every file of the checkpoint and its size, written last: what damage is told by


class CheckpointDamaged(ValueError):
    """A checkpoint directory with a file missing or cut short (a copy that failed, a full disk): not a
    checkpoint of another config. The message names the file."""


def write_manifest(directory: str | os.PathLike) -> None:
    """Record every file under ``directory`` with its size (``check_manifest`` compares them before a restore)."""
    root = Path(directory)
    files = {str(path.relative_to(root)): path.stat().st_size for path in sorted(root.rglob("*"))
             if path.is_file() and path.name != FILES_MANIFEST}
    with open(root / FILES_MANIFEST, "w") as f:
        json.dump({"files": files}, f, indent=0)


def check_manifest(directory: str | os.PathLike, what: str = "checkpoint") -> None:
    """CheckpointDamaged naming the first file listed in the manifest that is missing or has another size;
    nothing to check in a directory written before manifests."""
    root = Path(directory)
    try:
        with open(root / FILES_MANIFEST) as f:
            files = json.load(f)["files"]
    except FileNotFoundError:
        return
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise CheckpointDamaged(f"{what} {root} is damaged: {FILES_MANIFEST} is unreadable ({error})") from None
    for name, size in files.items():
        path = root / name
        if not path.is_file():
            raise CheckpointDamaged(f"{what} {root} is damaged: {name} is missing")
        actual = path.stat().st_size
        if actual != size:
            state = "truncated" if actual < size else "longer than written"
            raise CheckpointDamaged(f"{what} {root} is damaged: {name} is {state} ({actual} of {size} bytes)")


# Words of TensorStore's and orbax's errors for a file that is gone or cut short (a checkpoint without a manifest).
DAMAGE_WORDS = ("NOT_FOUND", "DATA_LOSS", "OUT_OF_RANGE", "error while reading", "Error reading", "No such file",
                "truncated", "Unexpected end", "corrupt")


def is_damage(error: BaseException) -> bool:
    """Whether a restore error (or one it was raised from) says a file is missing or cut short, rather than that
    the tree does not fit."""
    while error is not None:
        if isinstance(error, (FileNotFoundError, EOFError)) or any(word in str(error) for word in DAMAGE_WORDS):
            return True
        error = error.__cause__ or error.__context__
    return False


def damage_message(what: str, directory, error: BaseException) -> str:
    """The one line for a damaged checkpoint without a manifest: TensorStore's first line, never its spec."""
    first = str(error).split(". See full TensorStore details")[0].splitlines()[0] if str(error) else ""
    return f"{what} {directory} is damaged: a data file is missing or truncated ({type(error).__name__}: {first})"


def claim_destination(directory: str | os.PathLike, overwrite: bool = False) -> None:
    """Refuse (ConversionError) to write a checkpoint into a folder that is not empty, unless ``overwrite``; with
    it, remove the checkpoint there first (a folder holding other files is still refused: nothing of the
    user's is deleted)."""
    from weights_convert.convert import ConversionError

    root = Path(directory).expanduser()
    if not root.is_dir() or not any(root.iterdir()):
        return
    if not overwrite:
        raise ConversionError(f"output {root} is not empty: choose an empty or new folder, or pass --overwrite to "
                              "replace the checkpoint there")
    ours = {CONFIG_FILE, PARAMS_DIR, PARTS_FILE, FILES_MANIFEST}
    others = sorted(p.name for p in root.iterdir() if p.name not in ours)
    if others or not (root / CONFIG_FILE).exists():
        raise ConversionError(f"output {root} holds files that are not an evict3r-jax checkpoint "
                              f"({', '.join(others[:4]) or 'no ' + CONFIG_FILE}): --overwrite replaces only a "
                              "checkpoint; choose an empty or new folder")
    for name in ours:
        path = root / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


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
    write_manifest(directory)
    return directory


def load_checkpoint(directory: str | os.PathLike, sharding: jax.sharding.Sharding | None = None):
    """(params, cfg) restored against the abstract params tree of the stored config.

    Every leaf is restored with an explicit sharding (default: replicated on the first device).
    """
    from evict3r_jax.model import abstract_params, stacked_camera_trunk_paths

    directory = os.path.abspath(os.fspath(directory))
    cfg_path = os.path.join(directory, CONFIG_FILE)
    if not os.path.exists(cfg_path):
        raise FileNotFoundError(f"{directory} is not an evict3r-jax checkpoint (no {CONFIG_FILE})")
    check_manifest(directory)
    with open(cfg_path) as f:
        cfg = config_from_dict(json.load(f))
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding),
                                    abstract_params(cfg))
    wanted = _leaf_paths(target)
    # Checkpoints written before the camera trunk got one parameter set per block hold it stacked: restored in
    # that layout, then split (model.split_stacked_camera_trunk).
    legacy = stacked_camera_trunk_paths(wanted)
    try:
        return _restore(directory, cfg, target, wanted, legacy)
    except Exception as error:  # noqa: BLE001 - sorted into damage (named) and everything else (re-raised)
        if is_damage(error):
            raise CheckpointDamaged(damage_message("checkpoint", directory, error)) from error
        raise


def _restore(directory: str, cfg: ModelConfig, target, wanted: dict, legacy: dict):
    from evict3r_jax.model import split_stacked_camera_trunk

    parts_path = os.path.join(directory, PARTS_FILE)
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
