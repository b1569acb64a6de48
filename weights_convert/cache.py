"""Convert a torch checkpoint once: the orbax copy of each (file, preset) is kept and loaded on later runs.

    converted = load_converted("checkpoints.pth", config.streamvggt_1b(), "streamvggt_1b", DEFAULT_CACHE_DIR)
    converted.params, converted.entry, converted.report      # report None: loaded from the cache

An entry is ``CACHE_DIR/<stem>-<preset>-<digest>``. The digest is of the file's content key when the caller has one
(a hub download's ETag: the same content is converted once, whichever revision or path named it), else of the
file's resolved path, size and modification time. Entries are written to a staging folder and renamed, so a
conversion cut short is never taken for a cached one.
"""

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

logger = logging.getLogger(__name__)

DEFAULT_CACHE_DIR = Path("~/.cache/evict3r-jax")


@dataclass
class Converted:
    params: Any
    cfg: config_lib.ModelConfig
    entry: Path                  # the orbax directory of the conversion
    report: Any = None           # the ConversionReport when converted now, None when loaded from the cache


def cache_entry(path: str | os.PathLike, preset: str, cache_dir: str | os.PathLike,
                content_key: str | None = None) -> Path:
    path = Path(path)
    if content_key is None:
        stat = path.stat()
        key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{preset}"
    else:
        key = f"content:{content_key}|{preset}"
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return Path(cache_dir).expanduser() / f"{path.stem}-{preset}-{digest}"


def load_converted(path: str | os.PathLike, cfg: config_lib.ModelConfig, preset: str,
                   cache_dir: str | os.PathLike = DEFAULT_CACHE_DIR, content_key: str | None = None,
                   list_all: bool = False) -> Converted:
    """The params of torch file ``path`` on ``cfg``: from its cache entry, or converted now and cached.

    Raises ConversionError (naming the file and its offenders) for a file that does not fit ``cfg``; an entry
    that cannot be read is converted again."""
    from weights_convert.checkpoint import CONFIG_FILE, load_checkpoint
    from weights_convert.convert import to_device
    from weights_convert.files import convert_torch_file, describe_report

    path = Path(path)
    entry = cache_entry(path, preset, cache_dir, content_key)
    if (entry / CONFIG_FILE).exists():
        try:
            params, stored = load_checkpoint(entry)
        except Exception as error:  # noqa: BLE001 - a damaged entry: convert again
            logger.warning("the converted copy %s cannot be read (%s: %s); converting %s again", entry,
                           type(error).__name__, error, path)
        else:
            logger.info("using the converted copy of %s in %s (nothing converted)", path, entry)
            return Converted(params, stored, entry)
    logger.info("converting %s onto preset %s (cached in %s)", path, preset, entry)
    params, report = convert_torch_file(path, cfg, list_all)
    logger.info("%s", describe_report(report))
    store(params, cfg, entry)  # the host tree: orbax stages less for numpy leaves than device arrays
    return Converted(to_device(params), cfg, entry, report)  # leaf by leaf: never the whole tree twice


def store(params, cfg: config_lib.ModelConfig, entry: Path) -> None:
    """Save a conversion as ``entry``, atomically; a failure is a warning (the caller has the params in memory)."""
    from weights_convert.checkpoint import save_checkpoint

    staging = None
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", dir=entry.parent))
        save_checkpoint(staging, params, cfg)
        if entry.exists():  # a damaged entry being replaced
            shutil.rmtree(entry, ignore_errors=True)
        os.replace(staging, entry)
        staging = None
    except Exception as error:  # noqa: BLE001
        logger.warning("could not cache the converted checkpoint in %s: %s", entry, error)
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
