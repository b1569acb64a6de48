"""Long-stream benchmark for an accelerator: a preset in bf16 streamed for many frames under an eviction budget.

    python -m evict3r_jax.benchmarks.gpu_stream                               # streamvggt_1b, 518x392, 1000 frames
    python -m evict3r_jax.benchmarks.gpu_stream --frames 2000 --budget 8000tok --json out/gpu_stream.json
    python -m evict3r_jax.benchmarks.gpu_stream --preset tiny --frames 4 --size 56x42    # a CPU smoke run

Random weights (``model.init_params``; results mean nothing, costs are real), cast to the bf16 mode with
``model.cast_params`` and a bf16 KV cache (``stream.init_state(..., dtype=bfloat16)``); ``--dtype float32`` for
the float32 model. Frames are synthetic (``benchmarks.streaming.random_frames``), a pool of ``--pool`` frames
placed on the device once and cycled, so neither disk nor host-to-device copies are timed.

What is timed: the step is compiled ahead of time (lower, compile reported), then every frame from a fresh state
(frame 0 included) until its outputs are ready (``block_until_ready``: one host sync per frame, as a streaming
user has). frames/s counts frames 1..N-1 (frame 0 is the first execution). Printed: frames/s, per-frame latency
(median, p90, max), frame ``--early-frame`` (10) against frame N-1 (a flat stream under a budget has a ratio
near 1), the KV cache's bytes and valid tokens per layer at the end, and peak memory: the device's
``peak_bytes_in_use`` (``jax.devices()[0].memory_stats()``) where the backend reports it, else the process's
peak RSS (both are printed where both exist).

Attention (``--attention``): ``default`` runs the step as the library builds it (``layers.blocked_attention``, or
the Pallas kernel where the library picks it for the backend); ``kernel`` forces the Pallas kernel
(``kernels.flash_attention``: Triton on GPU, Mosaic on TPU, interpret mode on CPU) in place of
``layers.blocked_attention`` while the step is traced, and fails if the step never called it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import config as config_lib
from evict3r_jax import eviction, layers, model, stream
from evict3r_jax.benchmarks.streaming import random_frames
from evict3r_jax.budgets import Budget
from evict3r_jax.trees import tree_bytes

DTYPES = {"bfloat16": jnp.bfloat16, "float32": jnp.float32}


def parse_size(text: str) -> tuple[int, int]:
    """'518x392' (width x height) -> (height, width)."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r}: use WIDTHxHEIGHT, e.g. 518x392") from None
    return h, w


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_memory() -> dict | None:
    """The first device's memory statistics (bytes), or None where the backend keeps none (CPU)."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        return None
    if not stats:
        return None
    keep = ("peak_bytes_in_use", "bytes_in_use", "bytes_limit", "largest_alloc_size")
    return {k: int(stats[k]) for k in keep if k in stats}


@contextlib.contextmanager
def attention(mode: str):
    """Yields the list of global-attention calls traced with the kernel (``kernel``), or None (``default``)."""
    if mode == "default":
        yield None
        return
    from evict3r_jax.kernels.flash_attention import flash_attention

    calls = []

    def kernel(q, k, v, allowed, block, with_key_totals):
        calls.append((tuple(q.shape), tuple(k.shape), str(q.dtype), bool(with_key_totals)))
        return flash_attention(q, k, v, allowed, block, with_key_totals)

    reference = layers.blocked_attention
    layers.blocked_attention = kernel
    try:
        yield calls
    finally:
        layers.blocked_attention = reference


def run(args) -> dict:
    cfg = config_lib.preset(args.preset)
    h, w = args.size
    n_frames = args.frames
    dtype = DTYPES[args.dtype]
    budget = Budget.parse(args.budget, horizon_frames=n_frames)
    tokens = cfg.tokens_per_frame(h, w)

    t = time.perf_counter()
    params = model.init_params(cfg, seed=args.seed)
    if dtype != jnp.float32:
        params = model.cast_params(params, dtype)
    params = jax.device_put(params)
    jax.block_until_ready(params)
    init_s = time.perf_counter() - t
    param_bytes = tree_bytes(params)

    pool = jax.device_put(random_frames(min(args.pool, n_frames), h, w, seed=args.seed))
    make_state = lambda: stream.init_state(cfg, (h, w), policy=args.policy, budget=budget, temp=args.temp,  # noqa: E731
                                           window=args.window, dtype=dtype, key_block=args.key_block)
    state = make_state()
    step = stream.make_step(cfg, policy=args.policy, key_block=args.key_block)
    with attention(args.attention) as kernel_calls:
        t0 = time.perf_counter()
        lowered = step.lower(params, state, pool[0])
        t1 = time.perf_counter()
    if kernel_calls is not None and not kernel_calls:
        raise RuntimeError("--attention kernel: the step never called layers.blocked_attention, so the kernel "
                           "was not used; the library's attention path has changed")
    compiled = lowered.compile()
    t2 = time.perf_counter()

    capacity = int(state.kv.valid.shape[1])
    cache_bytes = tree_bytes(state.kv)
    ms = []
    out = None
    for i in range(n_frames):
        s = time.perf_counter()
        out, state = compiled(params, state, pool[i % pool.shape[0]])
        jax.block_until_ready(out)
        ms.append(1e3 * (time.perf_counter() - s))
        if args.progress and (i + 1) % args.progress == 0:
            print(f"  frame {i + 1}/{n_frames}: {ms[-1]:.1f} ms", file=sys.stderr, flush=True)
    valid_end = np.asarray(out["stats"]["valid_tokens"]).tolist()

    early = min(args.early_frame, max(n_frames - 2, 0))
    last = n_frames - 1
    steady = ms[1:] if n_frames > 1 else ms
    mem = device_memory()
    return dict(
        preset=args.preset, size_wh=[w, h], frames=n_frames, dtype=args.dtype, policy=args.policy,
        budget=args.budget, attention=args.attention, kernel_calls=kernel_calls, tokens_per_frame=tokens,
        capacity_tokens_per_layer=capacity, layers=cfg.depth,
        backend=jax.default_backend(), device=str(jax.devices()[0]),
        device_kind=getattr(jax.devices()[0], "device_kind", None),
        params=model.count_params(params), param_bytes=param_bytes, cache_bytes=cache_bytes,
        init_s=init_s, lower_s=t1 - t0, compile_s=t2 - t1,
        first_frame_ms=ms[0], frames_per_s=len(steady) / (1e-3 * sum(steady)),
        median_ms=float(np.median(steady)), p90_ms=float(np.percentile(steady, 90)), max_ms=float(max(steady)),
        early_frame=early, early_frame_requested=args.early_frame, early_ms=ms[early],
        last_frame=last, last_ms=ms[last], last_over_early=ms[last] / ms[early],
        valid_tokens_end=valid_end,
        peak_device_bytes=None if mem is None else mem.get("peak_bytes_in_use"),
        device_memory=mem, peak_rss_mib=peak_rss_mib(),
        memory_source="device" if mem and "peak_bytes_in_use" in mem else "process RSS",
        ms=ms,
    )


def report(r: dict) -> str:
    mib = 2 ** 20
    lines = [
        f"gpu_stream: {r['preset']} at {r['size_wh'][0]}x{r['size_wh'][1]} ({r['tokens_per_frame']} tokens/frame), "
        f"{r['dtype']}, policy {r['policy']}, budget {r['budget']}, {r['frames']} frames",
        f"attention: {r['attention']}" + ("" if r["kernel_calls"] is None else
                                          f" (Pallas kernel traced in {len(r['kernel_calls'])} global-attention "
                                          f"call(s), q/k {r['kernel_calls'][0][:2]})"),
        f"backend: {r['backend']} ({r['device_kind'] or r['device']})",
        f"parameters: {r['params']:,} ({r['param_bytes'] / mib:.1f} MiB); KV cache {r['cache_bytes'] / mib:.1f} MiB "
        f"({r['capacity_tokens_per_layer']} slots x {r['layers']} layers)",
        f"init {r['init_s']:.1f} s, lower {r['lower_s']:.1f} s, compile {r['compile_s']:.1f} s, "
        f"first frame {r['first_frame_ms']:.1f} ms",
        f"frames/s: {r['frames_per_s']:.3f}",
        f"latency ms: median {r['median_ms']:.2f}, p90 {r['p90_ms']:.2f}, max {r['max_ms']:.2f}",
        f"frame {r['early_frame']} latency: {r['early_ms']:.2f} ms"
        + ("" if r["early_frame"] == r["early_frame_requested"] else f" (frame {r['early_frame_requested']} "
           f"requested; the stream is shorter)"),
        f"frame {r['last_frame']} latency: {r['last_ms']:.2f} ms (x{r['last_over_early']:.3f} of frame "
        f"{r['early_frame']})",
        f"valid tokens per layer at the end: {r['valid_tokens_end']}",
    ]
    if r["peak_device_bytes"] is not None:
        lines.append(f"peak device memory: {r['peak_device_bytes'] / mib:.1f} MiB (device memory_stats)")
    else:
        lines.append("peak device memory: not reported by this backend; see peak RSS")
    lines.append(f"peak RSS: {r['peak_rss_mib']:.1f} MiB")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evict3r_jax.benchmarks.gpu_stream",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--preset", default="streamvggt_1b", choices=sorted(config_lib.PRESETS),
                    help="model config (streamvggt_1b)")
    ap.add_argument("--size", type=parse_size, default=(392, 518), metavar="WxH", help="frame size (518x392)")
    ap.add_argument("--frames", type=int, default=1000, help="frames to stream (1000)")
    ap.add_argument("--budget", default="4000tok",
                    help="cache budget: 4000tok (tokens per layer, default), 512MB, or a fraction of --frames")
    ap.add_argument("--policy", default="evict3r", choices=sorted(eviction.POLICIES), help="(evict3r)")
    ap.add_argument("--dtype", default="bfloat16", choices=sorted(DTYPES), help="model and cache dtype (bfloat16)")
    ap.add_argument("--attention", default="default", choices=["default", "kernel"],
                    help="default: the library's attention; kernel: force the Pallas flash-attention kernel")
    ap.add_argument("--temp", type=float, default=1.5, help="allocation temperature (1.5)")
    ap.add_argument("--window", type=int, default=0, help="recent frames hard-protected (0)")
    ap.add_argument("--key-block", type=int, default=stream.DEFAULT_KEY_BLOCK,
                    help=f"key block of the blocked attention ({stream.DEFAULT_KEY_BLOCK})")
    ap.add_argument("--early-frame", type=int, default=10, help="the early frame compared with the last (10)")
    ap.add_argument("--pool", type=int, default=16, help="distinct synthetic frames, cycled (16)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--progress", type=int, default=0, help="print a line every this many frames (0: never)")
    ap.add_argument("--json", help="also write the results (with every frame's latency) to this JSON file")
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error("--frames must be >= 1")
    try:
        config_lib.check_image_size(config_lib.preset(args.preset), *args.size)
        result = run(args)
    except ValueError as e:  # an impossible budget, a bad size
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report(result), flush=True)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
