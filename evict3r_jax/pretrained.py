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
RELEASED_CHECKPOINT = "hf:lch01/StreamVGGT"   # the released StreamVGGT weights (checkpoints.pth), by hub name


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
    return _tree_from_npz(path, model.abstract_params(cfg), "this preset")


def _tree_from_npz(path: str | os.PathLike, abstract: dict, what: str, prefix: str = "") -> dict:
    """The leaves of ``abstract`` from the npz keys ``prefix + path``; missing, extra or misshapen keys are an error."""
    with np.load(path) as npz:
        stored = {k[len(prefix):]: npz[k] for k in npz.files if k.startswith(prefix)}
        outside = [k for k in npz.files if not k.startswith(prefix)]
    stored = _split_stacked_camera_trunk(stored)
    names = {_path_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    missing = sorted(set(names) - set(stored))
    extra = sorted(outside + [prefix + k for k in set(stored) - set(names)])
    wrong = sorted(k for k in set(names) & set(stored) if tuple(stored[k].shape) != tuple(names[k].shape))
    if missing or extra or wrong:
        raise ValueError(f"{path} does not fit {what}: missing {missing[:5]}, extra {extra[:5]}, "
                         f"wrong shape {wrong[:5]}")
    return jax.tree_util.tree_map_with_path(lambda p, leaf: stored[_path_name(p)].astype(leaf.dtype), abstract)


def _split_stacked_camera_trunk(stored: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """npz files written before the camera trunk got one parameter set per block (model.split_stacked_camera_trunk)."""
    flat = model.split_stacked_camera_trunk({tuple(name.split("/")): v for name, v in stored.items()})
    return {"/".join(map(str, path)): v for path, v in flat.items()}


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
    track_head = _tree_from_npz(folder / PARAMS_FILE, model.abstract_params(cfg)["track_head"],
                                f"the track head of preset {info['preset']}", prefix="track_head/")
    return cfg, {**base, "track_head": track_head}


def shipped_names() -> dict[str, str]:
    """{preset: the shipped weights of that preset}: ``{"small": "small_scenes", "small_track": "small_scenes_track"}``."""
    found = {}
    for folder in sorted(WEIGHTS_DIR.iterdir()):
        if (folder / PARAMS_FILE).exists() and (folder / INFO_FILE).exists():
            found.setdefault(pretrained_info(folder.name)["preset"], folder.name)
    return found


def shipped_for(preset: str) -> str | None:
    """The shipped weights of ``preset``, or None when there are none."""
    return shipped_names().get(preset)


def load(source: str | os.PathLike = DEFAULT_NAME, preset: str | None = None,
         cache_dir: str | os.PathLike | None = None) -> tuple[config.ModelConfig, dict]:
    """(cfg, params) from any source of weights:

        pretrained.load()                          # the shipped small_scenes (preset small)
        pretrained.load("small_scenes_track")      # shipped weights by name
        pretrained.load("hf:lch01/StreamVGGT")     # the released checkpoint, downloaded and converted once
        pretrained.load("checkpoints.pth")         # a torch file, converted once
        pretrained.load("ckpt/streamvggt_1b")      # an orbax directory of `evict3r-jax convert`
        pretrained.load("params.npz", "small")     # an npz of save_params_npz, of ``preset``

    A hub name (``hf:OWNER/REPO[/FILE][@REVISION]``, FILE default checkpoints.pth) comes through huggingface_hub's
    cache; torch files are converted onto ``preset`` (default streamvggt_1b) and the conversion kept under
    ``cache_dir`` (default ~/.cache/evict3r-jax), keyed by the file's content for a hub file, so the second call
    neither downloads nor converts. Problems are a ``weights_convert.ConversionError`` (a ``ValueError``) naming
    the file."""
    from weights_convert import hub
    from weights_convert.cache import DEFAULT_CACHE_DIR, load_converted

    content_key = None
    if hub.is_hub_spec(source):
        fetched = hub.download(hub.parse_hub_spec(source))
        source, content_key = fetched.path, fetched.content_key
    elif isinstance(source, str) and (WEIGHTS_DIR / source / PARAMS_FILE).exists():
        return load_pretrained(source)
    path = Path(source).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"no weights {source}: neither shipped weights ({', '.join(shipped_names().values())}), "
                                "a hub name (hf:OWNER/REPO), nor a file or directory")
    if path.suffix == ".npz":
        if preset is None:
            raise ValueError(f"{path}: an npz holds no config; name its preset")
        cfg = config.preset(preset)
        return cfg, load_params_npz(path, cfg)
    if path.is_dir():
        from weights_convert.checkpoint import load_checkpoint

        params, cfg = load_checkpoint(path)
        if preset is not None and config.preset(preset) != cfg:
            raise ValueError(f"{path} holds another architecture than preset {preset}")
        return cfg, params
    name = preset or "streamvggt_1b"
    converted = load_converted(path, config.preset(name), name,
                               DEFAULT_CACHE_DIR if cache_dir is None else cache_dir, content_key)
    return converted.cfg, converted.params


def image_size(name: str = DEFAULT_NAME) -> tuple[int, int]:
    """(width, height) the shipped weights were trained at (they work best on frames of that size)."""
    return tuple(pretrained_info(name)["size"])
