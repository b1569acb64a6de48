"""Start a DINOv2-patch-embed preset from trained conv-patch-embed weights (``small`` -> ``small_dino``).

    python -m evict3r_jax.train.grow --from small_scenes --preset small_dino --out runs/small_dino_init.npz

Every parameter the two presets share is copied. The DINOv2 encoder's patch projection is the conv's (the same
[patch, patch, 3, dim] kernel); its position embedding, tokens and blocks are drawn as ``model.init_params``
draws them, with the blocks' LayerScale shrunk by ``layerscale`` so that at the start the encoder adds a
position embedding to the conv's tokens and little else (its final LayerNorm still renormalises them).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

import jax

from evict3r_jax import config, model, pretrained

ENCODER = "aggregator/patch_embed/"


def _name(path) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def grow_dino_patch_embed(params: dict, cfg: config.ModelConfig, seed: int = 5, layerscale: float = 0.01) -> dict:
    """Params of ``cfg`` (patch_embed "dinov2") from ``params`` of the same model with a conv patch embed."""
    if cfg.patch_embed != "dinov2":
        raise ValueError("the target preset must have a DINOv2 patch embed")
    source = {_name(p): v for p, v in jax.tree_util.tree_flatten_with_path(params)[0]}
    conv = ENCODER + "proj/"
    if conv + "kernel" not in source:
        raise ValueError("the source params have no conv patch embed")

    def pick(path, fresh):
        name = _name(path)
        if name.startswith(ENCODER + "patch_embed/proj/"):
            stored = source[conv + name.rsplit("/", 1)[1]]
        elif name.startswith(ENCODER):
            scale = layerscale if name.startswith(ENCODER + "blocks/ls") else 1.0
            return scale * fresh
        elif name in source:
            stored = source[name]
        else:
            raise ValueError(f"the source params have no {name}")
        if stored.shape != fresh.shape:
            raise ValueError(f"{name}: source shape {stored.shape}, target {fresh.shape}")
        return stored

    return jax.tree_util.tree_map_with_path(pick, model.init_params(cfg, seed=seed))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.grow", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from", dest="source", default=pretrained.DEFAULT_NAME,
                   help="shipped weights name or an .npz of the conv preset (default %(default)s)")
    p.add_argument("--source-preset", default="small", help="preset of an .npz source (default %(default)s)")
    p.add_argument("--preset", default="small_dino", help="target preset (default %(default)s)")
    p.add_argument("--seed", type=int, default=5, help="seed of the new encoder parameters")
    p.add_argument("--layerscale", type=float, default=0.01, help="factor on the new blocks' LayerScale")
    p.add_argument("--out", required=True, help=".npz to write")
    args = p.parse_args(argv)
    try:
        if args.source.endswith(".npz"):
            params = pretrained.load_params(args.source, config.preset(args.source_preset))
        else:
            params = pretrained.load_pretrained(args.source)[1]
        grown = grow_dino_patch_embed(params, config.preset(args.preset), args.seed, args.layerscale)
    except (ValueError, FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(pretrained.save_params_npz(args.out, grown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
