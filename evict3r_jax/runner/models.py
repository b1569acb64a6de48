"""The weights of a run: the shipped trained weights of its preset (the default), a converted orbax directory, a
torch file or a hub name (hf:OWNER/REPO) converted on the fly (and cached), or random ones when asked for."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evict3r_jax import config as config_lib
from evict3r_jax import io as eio
from evict3r_jax import pretrained
from evict3r_jax.runner.options import DEFAULT_CACHE_DIR, RunError

logger = logging.getLogger("evict3r_jax.runner")

SHIPPED_WEIGHTS = pretrained.DEFAULT_NAME   # what a run without --checkpoint loads (evict3r_jax/weights/<name>)
SHIPPED_TRACK_PRESET = "small_track"        # the preset of a run with --track and neither --checkpoint nor --preset
DEFAULT_RANDOM_PRESET = "tiny"              # the preset of --random-weights without --preset
DEFAULT_RANDOM_TRACK_PRESET = "tiny_track"  # ... with --track
DEFAULT_CONVERT_PRESET = "streamvggt_1b"
TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors")
RANDOM_WEIGHTS_WARNING = (
    "!!! RANDOM WEIGHTS !!! the model runs with RANDOM WEIGHTS, so depth, points and poses mean nothing "
    f"(pass --checkpoint {pretrained.RELEASED_CHECKPOINT} for the released StreamVGGT weights, or leave out "
    "--random-weights for the shipped ones)"
)
NOT_THE_RELEASED_CHECKPOINT = f"{pretrained.TRAINED_ON} (not the released checkpoint)"


def shipped_preset(name: str = SHIPPED_WEIGHTS) -> str:
    """The preset of the shipped weights ``name`` (``small``)."""
    return pretrained.pretrained_info(name)["preset"]


def shipped_weights(checkpoint=None, preset: str | None = None, random_weights: bool = False,
                    track: bool = False) -> str | None:
    """The shipped weights a run with these options loads (None: a checkpoint, or random weights asked for).

    Without --checkpoint a run loads the shipped weights of its preset: small_scenes without --preset,
    small_scenes_track (small_scenes and a track head trained on top of it) with --track; a preset without shipped
    weights is an error in ``resolve_config`` unless --random-weights asks for random ones."""
    if checkpoint is not None or random_weights:
        return None
    if preset is None:
        preset = SHIPPED_TRACK_PRESET if track else shipped_preset()
    return pretrained.shipped_for(preset)


def pretrained_note(name: str = SHIPPED_WEIGHTS) -> str:
    """The line a run with the shipped weights shows in its log, its final report and its summary."""
    info = pretrained.pretrained_info(name)
    width, height = info["size"]
    base = f": {info['base']} with a track head trained on top of it" if "base" in info else ""
    return (f"weights: the shipped {name} (preset {info['preset']}{base}, trained at {width}x{height}), "
            f"{NOT_THE_RELEASED_CHECKPOINT}; pass --checkpoint {pretrained.RELEASED_CHECKPOINT} for the released "
            "StreamVGGT weights")


def _no_shipped_weights(preset: str) -> RunError:
    shipped = ", ".join(f"{name} for {p}" for p, name in pretrained.shipped_names().items())
    return RunError(f"option --preset {preset}: there are no shipped weights of this preset (shipped: {shipped}); "
                    f"pass --checkpoint (--checkpoint {pretrained.RELEASED_CHECKPOINT} for the released StreamVGGT "
                    f"weights), or --random-weights for RANDOM weights of {preset}")


@dataclass
class LoadedModel:
    """Parameters with their config and where they came from."""

    params: Any
    cfg: config_lib.ModelConfig
    config_name: str                       # a preset name, or "custom" for a checkpoint of another architecture
    checkpoint: str | None                 # the path or hf: name the user gave, None for shipped or random weights
    converted_dir: str | None = None       # the orbax directory actually loaded (the cache entry for a .pth)
    random_weights: bool = False
    conversion: dict | None = None         # the converter's report when a torch file was converted now
    pretrained: str | None = None          # the shipped weights' name (evict3r_jax.pretrained) when loaded
    random_reason: str | None = None       # why the weights are random ("--random-weights")
    hub: dict | None = None                # where a hf: checkpoint came from (weights_convert.hub.Fetched.record)

    @property
    def note(self) -> str | None:
        """What to tell the user about the shipped weights (None for a checkpoint or random weights)."""
        return pretrained_note(self.pretrained) if self.pretrained is not None else None

    @property
    def warning(self) -> str | None:
        """The loud random-weights warning (None for trained weights)."""
        if not self.random_weights:
            return None
        return RANDOM_WEIGHTS_WARNING + (f" [{self.random_reason}]" if self.random_reason else "")


def _preset(name: str) -> config_lib.ModelConfig:
    try:
        return config_lib.preset(name)
    except ValueError as error:
        raise RunError(f"option --preset: {error}") from None


def convert_checkpoint(source: str | os.PathLike, destination: str | os.PathLike,
                       preset: str = DEFAULT_CONVERT_PRESET):
    """Convert a torch checkpoint (a file, or ``hf:OWNER/REPO[/FILE][@REVISION]``) into an orbax directory (the
    ``convert`` command). Returns the report."""
    from weights_convert import ConversionError
    from weights_convert.files import convert_file

    _preset(preset)
    try:
        report = convert_file(source, destination, preset, list_all=logger.isEnabledFor(logging.DEBUG),
                              progress=logger.isEnabledFor(logging.INFO))
    except ConversionError as error:
        raise RunError(str(error)) from error
    logger.info("wrote %s (preset %s)", destination, preset)
    return report


def _load_orbax(directory: Path):
    from weights_convert import load_checkpoint
    from weights_convert.checkpoint import CheckpointDamaged

    try:
        return load_checkpoint(directory)
    except FileNotFoundError as error:
        raise RunError(f"checkpoint {directory}: {error}") from error
    except CheckpointDamaged as error:  # a file gone or cut short, not another config
        raise RunError(str(error)) from error
    except Exception as error:  # orbax reports missing/extra leaves and shape mismatches with many types
        text = "\n".join(line for line in str(error).splitlines() if "partial_restore" not in line)
        raise RunError(f"checkpoint {directory} does not match its config (missing, extra or misshapen "
                       f"parameters; {type(error).__name__}):\n{text}") from error


def _check_random_weights(checkpoint, random_weights: bool) -> None:
    if random_weights and checkpoint is not None:
        raise RunError("option --random-weights: a run has either --checkpoint or --random-weights, not both")


def _hub_ref(checkpoint: str):
    from weights_convert import hub

    try:
        ref = hub.parse_hub_spec(checkpoint)
    except hub.HubError as error:
        raise RunError(str(error)) from None
    if Path(ref.filename).suffix.lower() not in TORCH_SUFFIXES:
        raise RunError(f"option --checkpoint {checkpoint}: {ref.filename} is not a torch file "
                       f"({', '.join(TORCH_SUFFIXES)})")
    return ref


def resolve_config(checkpoint: str | os.PathLike | None = None, preset: str | None = None,
                   random_weights: bool = False, track: bool = False):
    """(config, its name) that ``load_model`` will load, without loading or downloading any weights."""
    from weights_convert.files import preset_name_of

    _check_random_weights(checkpoint, random_weights)
    if checkpoint is None:
        shipped = shipped_weights(checkpoint, preset, random_weights, track)
        if shipped is not None:
            name = shipped_preset(shipped)
        elif random_weights:
            name = preset or (DEFAULT_RANDOM_TRACK_PRESET if track else DEFAULT_RANDOM_PRESET)
        else:
            _preset(preset)  # an unknown preset says so first
            raise _no_shipped_weights(preset)
        return _preset(name), name
    if isinstance(checkpoint, str) and checkpoint.startswith("hf:"):
        _hub_ref(checkpoint)
        name = preset or DEFAULT_CONVERT_PRESET
        return _preset(name), name
    path = Path(checkpoint).expanduser()
    if not path.exists():
        raise RunError(f"option --checkpoint: {path} does not exist")
    if path.is_dir():
        from weights_convert.checkpoint import CONFIG_FILE, config_from_dict

        try:
            cfg = config_from_dict(eio.read_json(path / CONFIG_FILE))
        except FileNotFoundError:
            raise RunError(f"option --checkpoint: {path} is not a checkpoint directory (no {CONFIG_FILE}; "
                           "make one with `evict3r-jax convert`)") from None
        except (ValueError, TypeError, KeyError) as error:
            raise RunError(f"checkpoint {path}: {CONFIG_FILE} is not a valid config: {error}") from error
        name = preset_name_of(cfg)
        if preset is not None and _preset(preset) != cfg:
            raise RunError(f"option --preset {preset}: checkpoint {path} holds a different architecture "
                           f"({name}); leave --preset out to use the checkpoint's")
        return cfg, name
    if path.suffix.lower() not in TORCH_SUFFIXES:
        raise RunError(f"option --checkpoint: {path} is neither a checkpoint directory nor a torch file "
                       f"({', '.join(TORCH_SUFFIXES)}) nor a hub name (hf:OWNER/REPO[/FILE][@REVISION])")
    name = preset or DEFAULT_CONVERT_PRESET
    return _preset(name), name


def load_model(checkpoint: str | os.PathLike | None = None, preset: str | None = None,
               cache_dir: str | os.PathLike | None = None, seed: int = 0,
               random_weights: bool = False, track: bool = False) -> LoadedModel:
    """Parameters for a run.

    checkpoint: None (the shipped weights of ``preset``: small_scenes without a preset, small_scenes_track with
        ``track``; a preset without shipped weights is a RunError unless ``random_weights``), an orbax directory
        written by ``convert`` (its config is used; a ``preset`` that disagrees is an error), a torch
        .pth/.pt/.safetensors file, or a hub name ``hf:OWNER/REPO[/FILE][@REVISION]`` (FILE default
        checkpoints.pth; downloaded into huggingface_hub's cache, ``weights_convert.hub``). Torch files are
        converted onto ``preset`` (default streamvggt_1b) and cached under ``cache_dir``, keyed by the file's path,
        size and mtime, or for a hub file by its content (ETag), so the next run loads the cached orbax directory.
    random_weights: random weights of ``preset`` (default tiny, tiny_track with ``track``) seeded by ``seed``; with
        a checkpoint it is an error.
    track: the run tracks points (``--track``): without a checkpoint or preset the shipped track head.
    """
    cfg, name = resolve_config(checkpoint, preset, random_weights, track)
    if checkpoint is None:
        shipped = shipped_weights(checkpoint, preset, random_weights, track)
        if shipped is not None:
            cfg, params = pretrained.load_pretrained(shipped)
            loaded = LoadedModel(params, cfg, name, None, pretrained=shipped)
            logger.info("%s", loaded.note)
            return loaded
        from evict3r_jax import model

        loaded = LoadedModel(model.init_params(cfg, seed=seed), cfg, name, None, random_weights=True,
                             random_reason="--random-weights")
        logger.warning("%s", loaded.warning)
        return loaded
    fetched = None
    if isinstance(checkpoint, str) and checkpoint.startswith("hf:"):
        from weights_convert import hub

        try:
            fetched = hub.download(_hub_ref(checkpoint), progress=logger.isEnabledFor(logging.INFO))
        except hub.HubError as error:
            raise RunError(str(error)) from None
        path = fetched.path
    else:
        path = Path(checkpoint).expanduser()
    if path.is_dir():
        params, cfg = _load_orbax(path)
        logger.info("loaded checkpoint %s (%s)", path, name)
        return LoadedModel(params, cfg, name, str(checkpoint), str(path))
    from weights_convert import ConversionError
    from weights_convert.cache import load_converted
    from weights_convert.files import report_dict

    cache_root = Path(cache_dir if cache_dir is not None else DEFAULT_CACHE_DIR).expanduser()
    try:
        converted = load_converted(path, cfg, name, cache_root, fetched.content_key if fetched else None,
                                   list_all=logger.isEnabledFor(logging.DEBUG))
    except ConversionError as error:
        raise RunError(str(error)) from error
    return LoadedModel(converted.params, converted.cfg, name, str(checkpoint), str(converted.entry),
                       conversion=report_dict(converted.report) if converted.report is not None else None,
                       hub=fetched.record() if fetched else None)
