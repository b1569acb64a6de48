#!/usr/bin/env python
"""Goldens of upstream StreamVGGT's bf16 mode: streaming inference with the aggregator under CPU bf16 autocast.

Usage:
    python tests/golden/bf16/make_bf16_goldens.py --upstream-src /path/to/StreamVGGT/src

This file contains no upstream code: it imports the upstream package from the given path through
tests/golden/make_goldens.py, builds the tiny_conv and tiny_dino models of the float32 goldens (the same seeded
re-initialisation; the state dicts and images are checked against tests/golden/{name}.npz), and streams their
frames with ``model.inference`` once more with the aggregator under ``torch.autocast("cpu", torch.bfloat16)``.
The heads get float32 tokens and run without autocast, as upstream's own ``autocast(enabled=False)`` around the
heads does on CUDA; the KV cache stays as autocast leaves it (bf16).

Files written (next to this script):
    {name}.npz    stream/{depth, depth_conf, world_points, world_points_conf, pose_enc} of the bf16 run (float32)
    {name}.json   the upstream commit, torch version, and each output's bf16-vs-f32 error (for reading only; the
                  test recomputes it from the arrays and the float32 goldens)
"""

import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import make_goldens  # noqa: E402

NAMES = ("tiny_conv", "tiny_dino")
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def aggregator_under_autocast(torch, model):
    """Wrap the aggregator's forward in CPU bf16 autocast; its token list goes to the heads as float32."""
    forward = model.aggregator.forward

    def wrapped(*args, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tokens, *rest = forward(*args, **kwargs)
        return ([t.float() for t in tokens], *rest)

    model.aggregator.forward = wrapped


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--upstream-src", required=True, help="the upstream StreamVGGT src/ folder")
    ap.add_argument("--out", default=HERE)
    args = ap.parse_args()
    if not os.path.isdir(os.path.join(args.upstream_src, "streamvggt")):
        sys.exit(f"--upstream-src {args.upstream_src}: no streamvggt/ package there")
    U = make_goldens.import_upstream(args.upstream_src)
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    for name in NAMES:
        cfg = make_goldens.CONFIGS[name]
        f32 = dict(np.load(os.path.join(os.path.dirname(HERE), f"{name}.npz")))
        model = make_goldens.build_model(torch, U, cfg)
        for k, v in model.state_dict().items():
            assert np.array_equal(make_goldens.to_np(v), f32["sd/" + k]), f"{name}: {k} differs from the f32 golden"
        images = make_goldens.make_images(torch, cfg["seed"] + 1, cfg["batch"], cfg["frames"], cfg["height"],
                                          cfg["width"])
        assert np.array_equal(make_goldens.to_np(images), f32["images"]), f"{name}: images differ"
        aggregator_under_autocast(torch, model)
        with torch.no_grad():
            bf16, _ = make_goldens.run_stream(torch, model, images)
        arrays = {f"stream/{k}": bf16[f"stream/{k}"] for k in OUTPUTS}
        np.savez_compressed(os.path.join(args.out, f"{name}.npz"), **arrays)
        meta = dict(upstream=f"{make_goldens.UPSTREAM_REPO}@{make_goldens.UPSTREAM_COMMIT}",
                    torch=torch.__version__, float32_golden=f"tests/golden/{name}.npz",
                    bf16_vs_f32={k: rel_err(arrays[f"stream/{k}"], f32[f"stream/{k}"]) for k in OUTPUTS},
                    bf16_vs_f32_layers={l: rel_err(bf16[f"stream/agg/{l}"], f32[f"stream/agg/{l}"])
                                        for l in range(cfg["aggregator"]["depth"])})
        with open(os.path.join(args.out, f"{name}.json"), "w") as fh:
            json.dump(meta, fh, indent=1)
        print(name, json.dumps(meta["bf16_vs_f32"]))


if __name__ == "__main__":
    main()
