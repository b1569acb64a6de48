"""Convert a torch state dict onto the abstract params tree of a config, refusing anything incomplete."""

from __future__ import annotations

import ctypes
import functools
import logging
import os
from dataclasses import dataclass, field
from typing import Mapping

import jax
import numpy as np

from evict3r_jax.config import ModelConfig
from weights_convert import rules

log = logging.getLogger(__name__)


class ConversionError(ValueError):
    """The state dict does not fit the config: lists every offending key, leaf or shape."""


@dataclass
class ConversionReport:
    mapped: int = 0
    skipped: list[str] = field(default_factory=list)      # recognised by a skip rule, not ported
    unmapped: list[str] = field(default_factory=list)     # no rule matches, or the target leaf does not exist
    unfilled: list[str] = field(default_factory=list)     # JAX leaves (or stacked layers) no key filled
    mismatched: list[str] = field(default_factory=list)   # "key: torch shape vs expected shape"
    duplicated: list[str] = field(default_factory=list)   # two keys writing the same leaf slot

    @property
    def ok(self) -> bool:
        return not (self.unmapped or self.unfilled or self.mismatched or self.duplicated)

    def summary(self) -> str:
        lines = [f"mapped {self.mapped} keys; skipped {len(self.skipped)} (recognised, not ported); "
                 f"unmapped {len(self.unmapped)}; unfilled {len(self.unfilled)}; "
                 f"shape mismatches {len(self.mismatched)}; duplicates {len(self.duplicated)}"]
        for name, items in (("unmapped source keys", self.unmapped), ("unfilled target leaves", self.unfilled),
                            ("shape mismatches", self.mismatched), ("duplicated targets", self.duplicated)):
            if items:
                lines.append(f"{name}:")
                lines.extend(f"  {x}" for x in items)
        return "\n".join(lines)


def _flat_leaves(tree) -> dict[str, jax.ShapeDtypeStruct]:
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out["/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)] = leaf
    return out


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        parts = path.split("/")
        for part in parts[:-1]:
            node = node.setdefault(int(part) if part.isdigit() else part, {})
        node[parts[-1]] = value
    return tree


def plan(shapes: Mapping[str, tuple[int, ...]], target: dict) -> tuple[ConversionReport, list]:
    """Check a state-dict layout (key -> torch shape) against an abstract target, allocating nothing.

    Returns the report and the placement list [(key, target path, layer index or None, layout)].
    """
    leaves = _flat_leaves(target)
    report = ConversionReport()
    placements, filled = [], {}
    for key, shape in shapes.items():
        resolved = rules.resolve(key)
        if resolved is None:
            report.unmapped.append(f"{key} (no rule)")
            continue
        rule, path, layer = resolved
        if rule.layout == "skip":
            report.skipped.append(key)
            continue
        leaf = leaves.get(path)
        if leaf is None:
            report.unmapped.append(f"{key} -> {path} (no such leaf in this config)")
            continue
        leaf_shape = tuple(leaf.shape)
        if layer is not None:
            if layer >= leaf_shape[0]:
                report.unmapped.append(f"{key} (layer {layer} >= depth {leaf_shape[0]})")
                continue
            leaf_shape = leaf_shape[1:]
        expected = rules.torch_shape(leaf_shape, rule.layout)
        if tuple(shape) != expected:
            report.mismatched.append(f"{key}: {tuple(shape)} vs expected {expected} for {path}")
            continue
        slot = (path, layer)
        if slot in filled:
            report.duplicated.append(f"{key} and {filled[slot]} -> {path}[{layer}]")
            continue
        filled[slot] = key
        placements.append((key, path, layer, rule.layout))
        report.mapped += 1
    for path, leaf in leaves.items():
        if path not in {p for p, _ in filled}:
            report.unfilled.append(path)
            continue
        layers = {l for p, l in filled if p == path}
        if None not in layers:
            missing = sorted(set(range(leaf.shape[0])) - layers)
            if missing:
                report.unfilled.append(f"{path} layers {missing}")
    return report, placements


def convert_state_dict(state_dict: Mapping[str, object], cfg: ModelConfig, target: dict | None = None, *,
                       release_mapped_pages: bool = False):
    """torch state dict (tensors or arrays) -> (params as a nested dict of float32 numpy arrays, report).

    Raises ``ConversionError`` listing every unmapped key, unfilled leaf and shape mismatch. With
    ``release_mapped_pages`` (a dict from ``load_torch_state_dict``, memory-mapped), each converted tensor's pages
    of the file are given back as it goes (``release_source_pages``).
    """
    from evict3r_jax.model import abstract_params

    target = abstract_params(cfg) if target is None else target
    shapes = {k: tuple(v.shape) for k, v in state_dict.items()}
    report, placements = plan(shapes, target)
    if not report.ok:
        raise ConversionError("checkpoint does not match the config:\n" + report.summary())
    leaves = _flat_leaves(target)
    # np.empty: pages are touched only when a tensor is written, and every slot is written (plan checked it).
    out = {p: np.empty(leaf.shape, np.float32) for p, leaf in leaves.items()}
    # Only for a dict this code memory-mapped itself (load_torch_state_dict): pages a caller modified in a private
    # mapping would otherwise be dropped back to the file's contents.
    file_maps = file_backed_mappings() if release_mapped_pages else []
    for key, path, layer, layout in placements:
        source = state_dict[key]
        value = rules.to_jax_layout(_to_numpy(source), layout)
        if layer is None:
            out[path][...] = value
        else:
            out[path][layer] = value
        release_source_pages(source, file_maps)
    log.info("converted: %s", report.summary().splitlines()[0])
    return _unflatten(out), report


def file_backed_mappings() -> list[tuple[int, int]]:
    """(start, end) of this process's memory mappings backed by a regular file (Linux; [] elsewhere)."""
    try:
        with open("/proc/self/maps") as f:
            lines = f.readlines()
    except OSError:
        return []
    ranges = []
    for line in lines:
        fields = line.split(maxsplit=5)
        if len(fields) == 6 and fields[5].startswith("/"):
            start, end = (int(x, 16) for x in fields[0].split("-"))
            ranges.append((start, end))
    return ranges


def release_source_pages(tensor, file_maps: list[tuple[int, int]]) -> None:
    """Give back the resident pages of a converted tensor of a memory-mapped checkpoint.

    ``torch.load(mmap=True)`` maps the file privately; the pages a conversion reads stay resident (and count in
    the process's RSS) until the mapping goes. Dropping them tensor by tensor (madvise DONTNEED; a later read
    would fetch them from the file again) keeps the peak near the converted parameters alone, not the
    parameters plus the whole file. A no-op for numpy arrays, tensors whose memory is not a file mapping (their
    memory is their own), or off Linux.
    """
    storage = getattr(tensor, "untyped_storage", None)
    if storage is None or not hasattr(os, "sysconf"):
        return
    try:
        start, size = storage().data_ptr(), storage().nbytes()
    except (AttributeError, RuntimeError):
        return
    if not any(lo <= start and start + size <= hi for lo, hi in file_maps):
        return
    page = os.sysconf("SC_PAGE_SIZE")
    first, last = -(-start // page) * page, (start + size) // page * page  # whole pages inside the tensor
    if last > first:
        _libc().madvise(ctypes.c_void_p(first), ctypes.c_size_t(last - first), MADV_DONTNEED)


MADV_DONTNEED = 4


@functools.cache
def _libc():
    libc = ctypes.CDLL(None, use_errno=True)
    libc.madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    return libc


def to_device(tree: dict, device=None) -> dict:
    """Move a nested dict of numpy leaves to the device one leaf at a time, dropping each host leaf once it is
    copied (the dict is emptied as it goes), so host + device never hold more than the tree plus one leaf.
    ``jax.device_put`` of the whole tree would hold both copies at once (2x the parameters at peak)."""
    device = device or jax.devices()[0]
    out = {}
    for name in list(tree):
        value = tree.pop(name)
        out[name] = to_device(value, device) if isinstance(value, dict) else jax.device_put(value, device)
        del value
    return out


def _to_numpy(x) -> np.ndarray:
    if isinstance(x, np.ndarray):
        return x.astype(np.float32, copy=False)
    return x.detach().to("cpu").float().numpy()  # a torch tensor (bf16/fp16 checkpoints become float32)


def load_torch_state_dict(path: str | os.PathLike) -> Mapping[str, object]:
    """A .pth/.pt (``weights_only=True``, memory-mapped) or .safetensors state dict; unwraps {"model": ...}."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.endswith(".safetensors"):
        from safetensors.numpy import load_file

        return load_file(path)
    import torch

    try:
        sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except RuntimeError:  # old (non-zip) serialisation cannot be memory-mapped
        sd = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("model", "state_dict"):
        if isinstance(sd, dict) and wrapper in sd and isinstance(sd[wrapper], dict):
            sd = sd[wrapper]
    if not isinstance(sd, dict):
        raise ConversionError(f"{path} holds a {type(sd).__name__}, not a state dict")
    return sd
