"""Torch checkpoint files -> params or an orbax directory, with messages a user can act on.

    report = convert_file("checkpoints.pth", "ckpt/streamvggt_1b")          # python -m weights_convert IN OUT
    params, report = convert_torch_file("checkpoints.pth", config.tiny())

Every problem with the file (missing, unreadable, torch not installed, keys or shapes that do not fit) is a
``ConversionError`` whose message names the file and lists the offenders, and says which preset the file fits
when it fits another. The ``evict3r-jax`` tool uses these; nothing here imports the tool.
"""

from __future__ import annotations

import collections
import os
from pathlib import Path

from evict3r_jax import config as config_lib
from weights_convert import hub
from weights_convert.checkpoint import save_checkpoint
from weights_convert.convert import ConversionError, ConversionReport, convert_state_dict, load_torch_state_dict, plan

REPORT_ITEMS_SHOWN = 12


def preset_name_of(cfg: config_lib.ModelConfig) -> str:
    """The preset a config equals, or "custom"."""
    for name, make in config_lib.PRESETS.items():
        if make() == cfg:
            return name
    return "custom"


def report_dict(report: ConversionReport) -> dict:
    """A converter report as plain data (for summary.json)."""
    return {
        "mapped": int(report.mapped),
        "skipped_track_head": len(report.skipped),
        "unmapped": list(report.unmapped),
        "unfilled": list(report.unfilled),
        "mismatched": list(report.mismatched),
        "duplicated": list(getattr(report, "duplicated", [])),
    }


def describe_report(report: ConversionReport) -> str:
    """Multi-line report of a conversion that worked: mapped keys, the track-head keys skipped by prefix."""
    lines = [report.summary()]
    if report.skipped:
        prefixes = collections.Counter(".".join(key.split(".")[:2]) for key in report.skipped)
        lines.append("skipped (recognised, not ported): " +
                     ", ".join(f"{prefix}.* ({count})" for prefix, count in sorted(prefixes.items())))
    return "\n".join(lines)


def describe_offenders(report: ConversionReport, limit: int | None = REPORT_ITEMS_SHOWN) -> str:
    """A refusal: the summary line, then each list of offenders (at most ``limit`` of each)."""
    lines = [report.summary().splitlines()[0]]
    for title, items in (("unmapped source keys", report.unmapped), ("unfilled target leaves", report.unfilled),
                         ("shape mismatches", report.mismatched),
                         ("duplicated targets", getattr(report, "duplicated", []))):
        if items:
            lines.append(f"{title} ({len(items)}):")
            shown = items if limit is None else items[:limit]
            lines.extend(f"  {item}" for item in shown)
            if len(items) > len(shown):
                lines.append(f"  ... and {len(items) - len(shown)} more (--log-level debug lists them all)")
    return "\n".join(lines)


def matching_presets(shapes: dict, exclude: config_lib.ModelConfig) -> list[str]:
    """Presets whose architecture a state-dict layout fits (to suggest --preset); nothing is allocated."""
    from evict3r_jax import model

    found = []
    for name, make in config_lib.PRESETS.items():
        cfg = make()
        if cfg == exclude:
            continue
        try:
            if plan(shapes, model.abstract_params(cfg))[0].ok:
                found.append(name)
        except Exception:  # noqa: BLE001 - a suggestion only
            continue
    return found


def read_torch_file(path: str | os.PathLike):
    """The state dict of a .pth/.pt/.safetensors file; ConversionError naming the file when it cannot be read."""
    path = Path(path)
    try:
        return load_torch_state_dict(path)
    except ConversionError as error:
        raise ConversionError(f"checkpoint {path}: {error}") from error
    except ImportError as error:
        raise ConversionError(f"reading checkpoint {path} needs {error.name or 'torch'} "
                              "(pip install 'evict3r-jax[convert]')") from error
    except FileNotFoundError as error:
        raise ConversionError(f"checkpoint {path} does not exist") from error
    except Exception as error:  # torch's unpickling errors come in many types
        raise ConversionError(f"checkpoint {path} is unreadable: {type(error).__name__}: {error}") from error


def convert_torch_file(path: str | os.PathLike, cfg: config_lib.ModelConfig, list_all: bool = False):
    """A torch file -> (params, report); ConversionError listing the offenders (all of them with ``list_all``)."""
    from evict3r_jax import model

    path = Path(path)
    state_dict = read_torch_file(path)
    try:
        return convert_state_dict(state_dict, cfg, release_mapped_pages=True)  # read_torch_file mapped it
    except ConversionError as error:
        shapes = {key: tuple(value.shape) for key, value in state_dict.items()}
        report = plan(shapes, model.abstract_params(cfg))[0]
        message = f"checkpoint {path} does not fit preset {preset_name_of(cfg)!r}:\n" + \
            describe_offenders(report, None if list_all else REPORT_ITEMS_SHOWN)
        others = matching_presets(shapes, cfg)
        if others:
            message += f"\nit fits preset {others[0]!r}: pass --preset {others[0]}"
        raise ConversionError(message) from error


def convert_file(source: str | os.PathLike, destination: str | os.PathLike, preset: str = "streamvggt_1b",
                 list_all: bool = False, progress: bool = True) -> ConversionReport:
    """Convert a torch checkpoint file, or a hub file ``hf:OWNER/REPO[/FILE][@REVISION]`` (downloaded into the hub
    cache first, ``weights_convert.hub``), into an orbax directory; returns the report. Nothing is written on
    refusal."""
    if hub.is_hub_spec(source):
        source = hub.download(hub.parse_hub_spec(source), progress=progress).path
    source, destination = Path(source).expanduser(), Path(destination).expanduser()
    if not source.is_file():
        raise ConversionError(f"checkpoint {source} does not exist" if not source.exists()
                              else f"checkpoint {source} is not a file")
    if destination.exists() and not destination.is_dir():
        raise ConversionError(f"output {destination} exists and is not a directory")
    try:
        cfg = config_lib.preset(preset)
    except ValueError as error:
        raise ConversionError(f"option --preset: {error}") from None
    params, report = convert_torch_file(source, cfg, list_all)
    # The host (numpy) tree, in parts: measured on a random streamvggt_1b (4.68 GiB), saving it peaked at 6.33 GiB
    # against 8.10 for the same parts as device arrays (and 9.26 for device arrays in one orbax item).
    save_checkpoint(destination, params, cfg)
    return report
