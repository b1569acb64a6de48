"""The weights of a run: the shipped trained weights (the default), a converted orbax directory, a torch file
converted on the fly (and cached), or random."""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evict3r_jax import config as config_lib
from evict3r_jax import io as eio
from evict3r_jax import pretrained
from evict3r_jax.runner.options import DEFAULT_CACHE_DIR, RunError

logger = logging.getLogger("evict3r_jax.runner")

SHIPPED_WEIGHTS = pretrained.DEFAULT_NAME   # what a run without --checkpoint loads (evict3r_jax/weights/<name>)
DEFAULT_RANDOM_PRESET = "tiny"              # the preset of --random-weights without --preset
DEFAULT_CONVERT_PRESET = "streamvggt_1b"
TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors")
RANDOM_WEIGHTS_WARNING = (
    "!!! RANDOM WEIGHTS !!! the model runs with RANDOM WEIGHTS, so depth, points and poses mean nothing "
    "(convert a checkpoint with `evict3r-jax convert checkpoints.pth DIR` and pass --checkpoint DIR)"
)
NOT_THE_RELEASED_CHECKPOINT = f"{pretrained.TRAINED_ON} (not the released checkpoint)"


def shipped_preset(name: str = SHIPPED_WEIGHTS) -> str:
    """The preset of the shipped weights ``name`` (``small``)."""
    return pretrained.pretrained_info(name)["preset"]


def uses_shipped_weights(checkpoint=None, preset: str | None = None, random_weights: bool = False) -> bool:
    """Whether a run with these options loads the shipped weights: no checkpoint, no --random-weights, and no
    preset or the shipped weights' own."""
    return checkpoint is None and not random_weights and (preset is None or preset == shipped_preset())


def pretrained_note(name: str = SHIPPED_WEIGHTS) -> str:
    """The line a run with the shipped weights shows in its log, its final report and its summary."""
    info = pretrained.pretrained_info(name)
    width, height = info["size"]
    return (f"weights: the shipped {name} (preset {info['preset']}, trained at {width}x{height}), "
            f"{NOT_THE_RELEASED_CHECKPOINT}; pass --checkpoint for the released StreamVGGT weights")


@dataclass
class LoadedModel:
    """Parameters with their config and where they came from."""

    params: Any
    cfg: config_lib.ModelConfig
    config_name: str                       # a preset name, or "custom" for a checkpoint of another architecture
    checkpoint: str | None                 # the path the user gave, None for the shipped or random weights
    converted_dir: str | None = None       # the orbax directory actually loaded (the cache entry for a .pth)
    random_weights: bool = False
    conversion: dict | None = None         # the converter's report when a torch file was converted now
    pretrained: str | None = None          # the shipped weights' name (evict3r_jax.pretrained) when loaded
    random_reason: str | None = None       # why the weights are random ("--random-weights", a preset without any)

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


def convert_torch_checkpoint(path: str | os.PathLike, cfg: config_lib.ModelConfig):
    """A torch .pth/.safetensors file -> (params, report); RunError listing the offenders when it does not fit."""
    from weights_convert import ConversionError
    from weights_convert.files import convert_torch_file

    try:
        return convert_torch_file(path, cfg, list_all=logger.isEnabledFor(logging.DEBUG))
    except ConversionError as error:
        raise RunError(str(error)) from error


def convert_checkpoint(source: str | os.PathLike, destination: str | os.PathLike,
                       preset: str = DEFAULT_CONVERT_PRESET):
    """Convert a torch checkpoint into an orbax directory (the ``convert`` command). Returns the report."""
    from weights_convert import ConversionError
    from weights_convert.files import convert_file

    _preset(preset)
    try:
        report = convert_file(source, destination, preset, list_all=logger.isEnabledFor(logging.DEBUG))
    except ConversionError as error:
        raise RunError(str(error)) from error
    logger.info("wrote %s (preset %s)", destination, preset)
    return report


def _cache_entry(path: Path, preset: str, cache_dir: Path) -> Path:
    stat = path.stat()
    key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{preset}"
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_dir / f"{path.stem}-{preset}-{digest}"


def _load_orbax(directory: Path):
    from weights_convert import load_checkpoint

    try:
        return load_checkpoint(directory)
    except FileNotFoundError as error:
        raise RunError(f"checkpoint {directory}: {error}") from error
    except Exception as error:  # orbax reports missing/extra leaves and shape mismatches with many types
        text = "\n".join(line for line in str(error).splitlines() if "partial_restore" not in line)
        raise RunError(f"checkpoint {directory} does not match its config (missing, extra or misshapen "
                       f"parameters; {type(error).__name__}):\n{text}") from error


def _check_random_weights(checkpoint, random_weights: bool) -> None:
    if random_weights and checkpoint is not None:
        raise RunError("option --random-weights: a run has either --checkpoint or --random-weights, not both")


def resolve_config(checkpoint: str | os.PathLike | None = None, preset: str | None = None,
                   random_weights: bool = False):
    """(config, its name) that ``load_model`` will load, without loading any weights (cheap checks first)."""
    from weights_convert.files import preset_name_of

    _check_random_weights(checkpoint, random_weights)
    if checkpoint is None:
        if uses_shipped_weights(checkpoint, preset, random_weights):
            name = shipped_preset()
        else:
            name = preset or DEFAULT_RANDOM_PRESET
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
                       f"({', '.join(TORCH_SUFFIXES)})")
    name = preset or DEFAULT_CONVERT_PRESET
    return _preset(name), name


def load_model(checkpoint: str | os.PathLike | None = None, preset: str | None = None,
               cache_dir: str | os.PathLike | None = None, seed: int = 0,
               random_weights: bool = False) -> LoadedModel:
    """Parameters for a run.

    checkpoint: None (the shipped weights, ``pretrained.load_pretrained()``: preset ``small`` trained on
        generated scenes only, when ``preset`` is None or ``small``; random weights of ``preset`` seeded by
        ``seed`` for any other preset), an orbax directory written by ``convert`` (its config is used; a
        ``preset`` that disagrees is an error), or a torch .pth/.pt/.safetensors file, converted onto ``preset``
        (default streamvggt_1b) and cached under ``cache_dir`` keyed by the file's path, size and mtime, so the
        next run loads the cached orbax directory.
    random_weights: random weights of ``preset`` (default tiny) instead of the shipped ones; with a checkpoint
        it is an error.
    """
    cfg, name = resolve_config(checkpoint, preset, random_weights)
    if checkpoint is None and uses_shipped_weights(checkpoint, preset, random_weights):
        cfg, params = pretrained.load_pretrained(SHIPPED_WEIGHTS)
        loaded = LoadedModel(params, cfg, name, None, pretrained=SHIPPED_WEIGHTS)
        logger.info("%s", loaded.note)
        return loaded
    if checkpoint is None:
        from evict3r_jax import model

        why = ("--random-weights" if random_weights else
               f"--preset {name} has no shipped weights (they are preset {shipped_preset()})")
        loaded = LoadedModel(model.init_params(cfg, seed=seed), cfg, name, None, random_weights=True,
                             random_reason=why)
        logger.warning("%s", loaded.warning)
        return loaded
    path = Path(checkpoint).expanduser()
    if path.is_dir():
        params, cfg = _load_orbax(path)
        logger.info("loaded checkpoint %s (%s)", path, name)
        return LoadedModel(params, cfg, name, str(checkpoint), str(path))
    cache_root = Path(cache_dir if cache_dir is not None else DEFAULT_CACHE_DIR).expanduser()
    entry = _cache_entry(path, name, cache_root)
    from weights_convert.checkpoint import CONFIG_FILE

    if (entry / CONFIG_FILE).exists():
        logger.info("using the converted copy of %s in %s", path, entry)
        params, cfg = _load_orbax(entry)
        return LoadedModel(params, cfg, name, str(checkpoint), str(entry))
    logger.info("converting %s onto preset %s (cached in %s)", path, name, entry)
    params, report = convert_torch_checkpoint(path, cfg)
    from weights_convert.convert import to_device
    from weights_convert.files import describe_report, report_dict

    logger.info("%s", describe_report(report))
    _cache_conversion(params, cfg, entry)  # the host tree: orbax stages less for numpy leaves than device arrays
    params = to_device(params)  # leaf by leaf: host and device never both hold the whole tree
    return LoadedModel(params, cfg, name, str(checkpoint), str(entry), conversion=report_dict(report))


def _cache_conversion(params, cfg: config_lib.ModelConfig, entry: Path) -> None:
    """Save a conversion as ``entry``, atomically: a half-written conversion is never taken for a cached one."""
    from weights_convert import save_checkpoint

    staging = None
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", dir=entry.parent))
        save_checkpoint(staging, params, cfg)
        os.replace(staging, entry)
        staging = None
    except Exception as error:  # noqa: BLE001 - the run goes on with the params in memory
        logger.warning("could not cache the converted checkpoint in %s: %s", entry, error)
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
