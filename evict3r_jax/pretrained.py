"""The weights shipped in the package: a small StreamVGGT trained on generated scenes only.

    cfg, params = pretrained.load_pretrained()      # the ``small`` preset, trained at 112x84
    info = pretrained.pretrained_info()             # how it was trained and what it reached

They were trained on this project's procedural rooms (``evict3r_jax.scenes``), never on real images: they make
the tool's outputs mean something on scenes like those, and show what training does; they are no substitute for
the released checkpoint on real video. ``evict3r_jax/weights/<name>/`` holds ``params.npz`` (one array per
parameter, keyed by its path in the params tree) and ``info.json`` (preset, image size, training command and
time, metrics).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np

from evict3r_jax import config, model

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_NAME = "small_scenes"
PARAMS_FILE = "params.npz"
INFO_FILE = "info.json"
TRAINED_ON = "trained on generated scenes only"


def _path_name(path) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def save_params_npz(path: str | os.PathLike, params: dict) -> Path:
    flat = {_path_name(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(params)[0]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **flat)
    return path


def load_params_npz(path: str | os.PathLike, cfg: config.ModelConfig) -> dict:
    """Params of ``cfg`` from an npz written by save_params_npz; missing, extra or misshapen keys are an error."""
    abstract = model.abstract_params(cfg)
    with np.load(path) as stored:
        stored = {k: stored[k] for k in stored.files}
    names = {_path_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    missing, extra = sorted(set(names) - set(stored)), sorted(set(stored) - set(names))
    wrong = sorted(k for k in set(names) & set(stored) if tuple(stored[k].shape) != tuple(names[k].shape))
    if missing or extra or wrong:
        raise ValueError(f"{path} does not fit this preset: missing {missing[:5]}, extra {extra[:5]}, "
                         f"wrong shape {wrong[:5]}")
    return jax.tree_util.tree_map_with_path(lambda p, leaf: stored[_path_name(p)].astype(leaf.dtype), abstract)


def load_params(source: str | os.PathLike, cfg: config.ModelConfig) -> dict:
    """Params from an .npz file (save_params_npz) or a converted orbax checkpoint directory (`convert`)."""
    source = Path(source)
    if source.suffix == ".npz":
        return load_params_npz(source, cfg)
    from weights_convert.checkpoint import load_checkpoint

    params, stored_cfg = load_checkpoint(source)
    if stored_cfg != cfg:
        raise ValueError(f"{source} holds another architecture than the one asked for")
    return jax.tree_util.tree_map(np.asarray, params)


def pretrained_info(name: str = DEFAULT_NAME) -> dict:
    return json.loads((WEIGHTS_DIR / name / INFO_FILE).read_text())


def load_pretrained(name: str = DEFAULT_NAME) -> tuple[config.ModelConfig, dict]:
    """(cfg, params) of the shipped weights ``name`` (numpy float32 leaves).

    Weights whose info names a ``base`` (``small_scenes_track``: a track head trained on top of ``small_scenes``)
    ship only the parameters they add (the ``track_head`` subtree); the rest are the base weights'."""
    folder = WEIGHTS_DIR / name
    if not (folder / PARAMS_FILE).exists():
        raise FileNotFoundError(f"no shipped weights {name!r} in {WEIGHTS_DIR}")
    info = pretrained_info(name)
    cfg = config.preset(info["preset"])
    if "base" not in info:
        return cfg, load_params_npz(folder / PARAMS_FILE, cfg)
    base_cfg, base = load_pretrained(info["base"])
    if cfg.replace(with_track_head=False, track=base_cfg.track) != base_cfg:
        raise ValueError(f"shipped weights {name!r}: base {info['base']!r} is not preset {info['preset']} "
                         "without its track head")
    abstract = model.abstract_params(cfg)["track_head"]
    with np.load(folder / PARAMS_FILE) as stored:
        head = {k.split("/", 1)[1]: stored[k] for k in stored.files if k.startswith("track_head/")}
        extra = [k for k in stored.files if not k.startswith("track_head/")]
    names = {_path_name(p): leaf.shape for p, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    if extra or set(head) != set(names) or any(tuple(head[k].shape) != tuple(v) for k, v in names.items()):
        raise ValueError(f"{folder / PARAMS_FILE} does not hold exactly the track head of preset {info['preset']}")
    track_head = jax.tree_util.tree_map_with_path(lambda p, leaf: head[_path_name(p)].astype(leaf.dtype), abstract)
    return cfg, {**base, "track_head": track_head}


def image_size(name: str = DEFAULT_NAME) -> tuple[int, int]:
    """(width, height) the shipped weights were trained at (they work best on frames of that size)."""
    return tuple(pretrained_info(name)["size"])
