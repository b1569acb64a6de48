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


def save_checkpoint(directory: str | os.PathLike, params: dict, cfg: ModelConfig) -> str:
    directory = os.path.abspath(os.fspath(directory))
    os.makedirs(directory, exist_ok=True)
    with _checkpointer() as ckpt:
        ckpt.save(os.path.join(directory, PARAMS_DIR), args=ocp.args.StandardSave(params), force=True)
    with open(os.path.join(directory, CONFIG_FILE), "w") as f:
        json.dump(config_to_dict(cfg), f, indent=2)
    return directory


def load_checkpoint(directory: str | os.PathLike, sharding: jax.sharding.Sharding | None = None):
    """(params, cfg) restored against the abstract params tree of the stored config.

    Every leaf is restored with an explicit sharding (default: replicated on the first device).
    """
    from evict3r_jax.model import abstract_params

    directory = os.path.abspath(os.fspath(directory))
    cfg_path = os.path.join(directory, CONFIG_FILE)
    if not os.path.exists(cfg_path):
        raise FileNotFoundError(f"{directory} is not an evict3r-jax checkpoint (no {CONFIG_FILE})")
    with open(cfg_path) as f:
        cfg = config_from_dict(json.load(f))
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding),
                                    abstract_params(cfg))
    with _checkpointer() as ckpt:
        params = ckpt.restore(os.path.join(directory, PARAMS_DIR), args=ocp.args.StandardRestore(target))
    return params, cfg
