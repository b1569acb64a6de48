"""Benchmark: the jitted JAX streaming step against upstream ``StreamVGGT.inference`` on the same random weights.

    evict3r-jax benchmark                          # config.mid() at 518 wide x 392 high, 8 frames, JAX only
    STREAMVGGT_SRC=/path/StreamVGGT/src evict3r-jax benchmark       # ... and upstream torch on the same weights
    python -m evict3r_jax.benchmarks.streaming --upstream-src /path/StreamVGGT/src --threads 2
    evict3r-jax benchmark --breakdown --frames 16 --threads 1      # per component, both sides, FLOPs and rates

What is timed:
  * JAX: the step is compiled ahead of time (``lower`` and ``compile`` reported separately), run once untimed on a
    throw-away state (first execution), then over the stream frame by frame, each frame until its outputs are
    ready (``block_until_ready``). The KV cache holds all frames (capacity = number of frames), so every JAX frame
    attends over the same static number of slots; upstream's cache grows by one frame per step.
  * torch: upstream ``inference`` once untimed on the first two frames (warm-up), then timed over all frames; the
    time of frame i is measured between the starts of consecutive aggregator calls (a forward pre-hook), the last
    frame up to the return of ``inference``, so it covers the aggregator, the camera head and both DPT heads.
  * ``--repeats N`` times N streams per side and keeps, per frame, the minimum (robust to a busy machine).

With upstream, the upstream model is built with torch's default (seeded) initialisation, from the constructor
arguments that match our config (without the track head), and its state dict is converted with our converter,
so both sides run identical weights; the printout includes the max relative difference of their outputs.
The upstream package is imported from the given path at run time; nothing of it is copied here.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import resource
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import config as config_lib
from evict3r_jax import hardware, stream
from evict3r_jax.config import ModelConfig

OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (ru_maxrss, KiB on Linux), in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ------------------------------------------------------------------------------------------------------------------
# The upstream model for one of our configs
# ------------------------------------------------------------------------------------------------------------------

def _loadavg() -> tuple[float, ...] | None:
    try:
        return tuple(round(x, 2) for x in os.getloadavg())
    except (AttributeError, OSError):
        return None


def upstream_kwargs(cfg: ModelConfig) -> dict:
    """The upstream constructor arguments of a config: Aggregator, DinoVisionTransformer, CameraHead, DPTHead.

    The aggregator is built with ``patch_embed="conv"`` and, for a DINOv2 config, its patch embed is replaced by
    a DinoVisionTransformer of the config's sizes (upstream's ``vit_*`` factories fix the depth); the DINO keyword
    arguments are those upstream's Aggregator passes to its factories.
    """
    if cfg.camera_iterations != 4:
        raise ValueError("upstream inference() runs 4 camera refinement iterations; the config has "
                         f"{cfg.camera_iterations}")
    agg = dict(img_size=cfg.dino.img_size if cfg.dino else 518, patch_size=cfg.patch_size, embed_dim=cfg.embed_dim,
               depth=cfg.depth, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio,
               num_register_tokens=cfg.num_register_tokens, patch_embed="conv", rope_freq=cfg.rope_freq)
    dino = None
    if cfg.patch_embed == "dinov2":
        d = cfg.dino
        dino = dict(img_size=d.img_size, patch_size=cfg.patch_size, embed_dim=d.embed_dim, depth=d.depth,
                    num_heads=d.num_heads, mlp_ratio=d.mlp_ratio, num_register_tokens=d.num_register_tokens,
                    interpolate_antialias=True, interpolate_offset=0.0, block_chunks=0, init_values=1.0)
    camera = dict(dim_in=2 * cfg.embed_dim, trunk_depth=cfg.camera_trunk_depth, num_heads=cfg.camera_num_heads,
                  mlp_ratio=cfg.camera_mlp_ratio)
    dpt = dict(dim_in=2 * cfg.embed_dim, patch_size=cfg.patch_size, features=cfg.dpt_features,
               out_channels=list(cfg.dpt_out_channels), intermediate_layer_idx=list(cfg.dpt_layers))
    return dict(aggregator=agg, dino=dino, camera_head=camera,
                depth_head=dict(dpt, output_dim=2, activation="exp", conf_activation="expp1"),
                point_head=dict(dpt, output_dim=4, activation="inv_log", conf_activation="expp1"))


def _stub_missing(module: str, attrs: dict) -> None:
    """Put a stub module into sys.modules when the real one is not installed (upstream imports
    ``transformers.file_utils.ModelOutput`` and ``huggingface_hub.PyTorchModelHubMixin`` only as base classes)."""
    top = module.split(".")[0]
    if module in sys.modules or importlib.util.find_spec(top) is not None:
        return
    parent = None
    for i, part in enumerate(module.split(".")):
        name = ".".join(module.split(".")[: i + 1])
        mod = sys.modules.get(name) or types.ModuleType(name)
        sys.modules[name] = mod
        if parent is not None:
            setattr(parent, part, mod)
        parent = mod
    for k, v in attrs.items():
        setattr(parent, k, v)


def import_upstream(src: str) -> types.SimpleNamespace:
    """The upstream classes, imported from ``src`` (the folder that contains ``streamvggt/``)."""
    src = os.path.abspath(src)
    if not os.path.isdir(os.path.join(src, "streamvggt")):
        raise FileNotFoundError(f"{src} does not contain streamvggt/ (pass the upstream src/ folder)")
    if src not in sys.path:
        sys.path.insert(0, src)
    _stub_missing("transformers.file_utils", {"ModelOutput": type("ModelOutput", (), {})})
    _stub_missing("huggingface_hub", {"PyTorchModelHubMixin": type("PyTorchModelHubMixin", (), {})})
    from streamvggt.heads.camera_head import CameraHead
    from streamvggt.heads.dpt_head import DPTHead
    from streamvggt.layers.attention import MemEffAttention
    from streamvggt.layers.block import Block
    from streamvggt.layers.vision_transformer import DinoVisionTransformer
    from streamvggt.models.aggregator import Aggregator
    from streamvggt.models.streamvggt import StreamVGGT

    return types.SimpleNamespace(StreamVGGT=StreamVGGT, Aggregator=Aggregator, CameraHead=CameraHead,
                                 DPTHead=DPTHead, DinoVisionTransformer=DinoVisionTransformer, Block=Block,
                                 MemEffAttention=MemEffAttention)


def build_upstream_model(src: str, cfg: ModelConfig, seed: int = 0):
    """An upstream StreamVGGT (no track head) of the config's sizes with torch's seeded default initialisation."""
    import torch

    U = import_upstream(src)
    kw = upstream_kwargs(cfg)
    torch.manual_seed(seed)
    model = U.StreamVGGT.__new__(U.StreamVGGT)  # __init__ would build the 1B-sized default modules
    torch.nn.Module.__init__(model)
    model.aggregator = U.Aggregator(**kw["aggregator"])
    if kw["dino"] is not None:
        model.aggregator.patch_embed = U.DinoVisionTransformer(
            block_fn=functools.partial(U.Block, attn_class=U.MemEffAttention), **kw["dino"])
    model.camera_head = U.CameraHead(**kw["camera_head"])
    model.point_head = U.DPTHead(**kw["point_head"])
    model.depth_head = U.DPTHead(**kw["depth_head"])
    model.track_head = None
    return model.eval()


def upstream_params(model, cfg: ModelConfig) -> dict:
    """Our params for an upstream model, through the converter (which refuses anything that does not fit)."""
    from weights_convert import convert_state_dict

    sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    params, report = convert_state_dict(sd, cfg)
    if not report.ok:
        raise RuntimeError(report.summary())
    return params


# ------------------------------------------------------------------------------------------------------------------
# Timing
# ------------------------------------------------------------------------------------------------------------------

def random_frames(n: int, height: int, width: int, seed: int = 0) -> np.ndarray:
    """Smooth random frames [n, H, W, 3] in [0, 1] (content does not change the cost)."""
    rng = np.random.default_rng(seed)
    lo = rng.uniform(0, 1, (n, max(2, height // 14), max(2, width // 14), 3)).astype(np.float32)
    rows = np.linspace(0, lo.shape[1] - 1, height).round().astype(int)
    cols = np.linspace(0, lo.shape[2] - 1, width).round().astype(int)
    noise = rng.uniform(-0.05, 0.05, (n, height, width, 3)).astype(np.float32)
    return np.clip(lo[:, rows][:, :, cols] + noise, 0.0, 1.0)


def time_jax(params: dict, cfg: ModelConfig, frames: np.ndarray, camera_mode: str = "upstream",
             repeats: int = 1, dtype: str = "float32") -> dict:
    """Compile times and per-frame latency of the streaming step (per frame, the minimum over ``repeats``
    streams, each from a fresh state); also the per-frame outputs (numpy). ``dtype="bfloat16"``: the bf16 mode
    (``model.cast_params``: aggregator matmuls in bf16 with f32 accumulation, a bf16 KV cache)."""
    from evict3r_jax import model as model_lib

    n, h, w, _ = frames.shape
    cache_dtype = jnp.dtype(dtype)
    if cache_dtype != jnp.float32:
        params = model_lib.cast_params(params, cache_dtype)
    params = jax.device_put(params)
    frames_d = [jax.device_put(f) for f in frames]
    step_fn = stream.make_step(cfg, camera_mode=camera_mode)
    init_state = functools.partial(stream.init_state, cfg, (h, w), capacity_frames=n, dtype=cache_dtype)
    state = init_state()
    t0 = time.perf_counter()
    lowered = step_fn.lower(params, state, frames_d[0])
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    hardware.release_free_heap()  # as the tool does after compiling (runner/pipeline.py)
    out, _ = compiled(params, state, frames_d[0])  # first execution, on a throw-away state (it is donated)
    jax.block_until_ready(out)
    t3 = time.perf_counter()
    runs, cpu = [], []
    for _ in range(repeats):
        state = init_state()
        jax.block_until_ready(state)
        ms, cpu_ms, outs = [], [], []
        for f in frames_d:
            s, c = time.perf_counter(), time.process_time()
            out, state = compiled(params, state, f)
            jax.block_until_ready(out)
            ms.append(1e3 * (time.perf_counter() - s))
            cpu_ms.append(1e3 * (time.process_time() - c))
            outs.append({k: np.asarray(out[k]) for k in OUTPUTS})
        runs.append(ms)
        cpu.append(cpu_ms)
    return dict(lower_s=t1 - t0, compile_s=t2 - t1, first_exec_ms=1e3 * (t3 - t2),
                ms=np.min(runs, axis=0).tolist(), runs_ms=runs, cpu_ms=np.min(cpu, axis=0).tolist(), outputs=outs)


def _aggregator_under_autocast(model):
    """Run upstream's aggregator under CPU bf16 autocast and hand the heads float32 tokens: the same mixed
    precision as our bf16 mode (aggregator matmuls and KV cache in bf16, heads in f32). Returns an undo."""
    import torch

    forward = model.aggregator.forward

    def to_f32(x):
        if isinstance(x, torch.Tensor) and x.dtype == torch.bfloat16:
            return x.float()
        if isinstance(x, (list, tuple)):
            return type(x)(to_f32(y) for y in x)
        return x

    def autocast_forward(*args, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = forward(*args, **kwargs)
        tokens, *rest = out
        return (to_f32(tokens), *rest)  # the rest (indices, the KV cache) as autocast left it

    model.aggregator.forward = autocast_forward
    return lambda: setattr(model.aggregator, "forward", forward)


def time_upstream(model, frames: np.ndarray, warmup_frames: int = 2, repeats: int = 1,
                  bf16_aggregator: bool = False) -> dict:
    """Per-frame latency of upstream ``inference`` over the frames (per frame, the minimum over ``repeats``
    runs), and its per-frame outputs (numpy). ``bf16_aggregator``: the aggregator under CPU bf16 autocast."""
    import torch

    views = [{"img": torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1)))[None]} for f in frames]
    starts = []
    hook = model.aggregator.register_forward_pre_hook(
        lambda mod, args: starts.append((time.perf_counter(), time.process_time())))
    undo = _aggregator_under_autocast(model) if bf16_aggregator else (lambda: None)
    try:
        with torch.no_grad():
            t = time.perf_counter()
            model.inference(views[:warmup_frames])
            warm_s = time.perf_counter() - t
            runs, cpu = [], []
            for _ in range(repeats):
                starts.clear()
                res = model.inference(views)
                bounds = starts + [(time.perf_counter(), time.process_time())]
                runs.append([1e3 * (bounds[i + 1][0] - bounds[i][0]) for i in range(len(frames))])
                cpu.append([1e3 * (bounds[i + 1][1] - bounds[i][1]) for i in range(len(frames))])
    finally:
        hook.remove()
        undo()
    outs = []
    f32 = lambda x: x.float().numpy()  # noqa: E731
    for r in res.ress:
        outs.append(dict(depth=f32(r["depth"][0, ..., 0]), depth_conf=f32(r["depth_conf"][0]),
                         world_points=f32(r["pts3d_in_other_view"][0]), world_points_conf=f32(r["conf"][0]),
                         pose_enc=f32(r["camera_pose"][0])))
    return dict(ms=np.min(runs, axis=0).tolist(), runs_ms=runs, cpu_ms=np.min(cpu, axis=0).tolist(),
                warmup_s=warm_s, outputs=outs)


def _output_errors(outs: list[dict], ref: list[dict]) -> dict:
    return {k: rel_err(np.stack([o[k] for o in outs]), np.stack([o[k] for o in ref])) for k in OUTPUTS}


def rel_err(ours, theirs) -> float:
    ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
    return float(np.abs(ours - theirs).max() / max(np.abs(theirs).max(), 1e-30))


def _cpu_kernel_setting() -> str:
    if jax.default_backend() != "cpu":
        return "not used (not a CPU backend)"
    from evict3r_jax.kernels import cpu_attention

    reason = cpu_attention.unavailable_reason()
    return f"off ({reason})" if reason else f"on, {os.environ.get('EVICT3R_CPU_THREADS', 'all CPUs')} threads"


def thread_settings(threads: int) -> dict:
    """What bounds the parallelism of each side (reported with the results)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = list(range(os.cpu_count() or 1))
    info = dict(cpus=cpus, xla_flags=os.environ.get("XLA_FLAGS", ""), jax_backend=jax.default_backend(),
                jax_device=str(jax.devices()[0]),
                matmul_precision=str(jax.config.jax_default_matmul_precision or "default"),
                cpu_attention_kernel=_cpu_kernel_setting())
    if "torch" in sys.modules:
        import torch

        info.update(torch_threads=torch.get_num_threads(), torch_interop_threads=torch.get_num_interop_threads())
    return info


def run_benchmark(cfg: ModelConfig | None = None, *, height: int = 392, width: int = 518, frames: int = 8,
                  seed: int = 0, upstream_src: str | None = None, threads: int = 2, camera_mode: str = "upstream",
                  repeats: int = 1, bf16: bool = False, print_fn=print) -> dict:
    """Time the JAX step (and upstream inference when ``upstream_src`` is given) and print the table.
    ``bf16``: also each side's bf16 mode (JAX: ``cast_params`` and a bf16 cache; upstream: its aggregator under
    CPU bf16 autocast), with each mode's difference from the same side's float32 outputs."""
    from evict3r_jax import model as model_lib

    cfg = config_lib.mid() if cfg is None else cfg
    config_lib.check_image_size(cfg, height, width)
    imgs = random_frames(frames, height, width, seed + 1)
    result: dict = dict(height=height, width=width, frames=frames, camera_mode=camera_mode, repeats=repeats,
                        loadavg_start=_loadavg())
    torch_model = None
    if upstream_src:
        import torch

        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # already set, or parallel work already ran in this process
            pass
        torch_model = build_upstream_model(upstream_src, cfg, seed)
        params = upstream_params(torch_model, cfg)
        result["weights"] = "upstream default init (torch seed %d), converted with weights_convert" % seed
    else:
        params = model_lib.init_params(cfg, seed=seed)
        result["weights"] = "model.init_params(seed=%d)" % seed
    result["num_params"] = model_lib.count_params(params)
    result["threads"] = thread_settings(threads)

    jx = time_jax(params, cfg, imgs, camera_mode, repeats)
    result["jax"] = {k: v for k, v in jx.items() if k != "outputs"}
    result["peak_rss_mb_after_jax"] = peak_rss_mb()
    if torch_model is not None:
        th = time_upstream(torch_model, imgs, repeats=repeats)
        result["torch"] = {k: v for k, v in th.items() if k != "outputs"}
        result["parity"] = {k: rel_err(np.stack([o[k] for o in jx["outputs"]]),
                                       np.stack([o[k] for o in th["outputs"]])) for k in OUTPUTS}
        result["ratio"] = [t / j for t, j in zip(th["ms"], jx["ms"])]
        result["mean_ratio_excl_frame0"] = float(np.mean(result["ratio"][1:])) if frames > 1 else None
    if bf16:
        jb = time_jax(params, cfg, imgs, camera_mode, repeats, dtype="bfloat16")
        result["jax_bf16"] = {k: v for k, v in jb.items() if k != "outputs"}
        result["jax_bf16_vs_f32"] = _output_errors(jb["outputs"], jx["outputs"])
        if torch_model is not None:
            tb = time_upstream(torch_model, imgs, repeats=repeats, bf16_aggregator=True)
            result["torch_bf16"] = {k: v for k, v in tb.items() if k != "outputs"}
            result["torch_bf16_vs_f32"] = _output_errors(tb["outputs"], th["outputs"])
    result["peak_rss_mb"] = peak_rss_mb()
    result["loadavg_end"] = _loadavg()
    print_fn(format_report(result))
    return result


def format_report(r: dict) -> str:
    t = r["threads"]
    lines = [f"StreamVGGT streaming benchmark: {r['frames']} frames of {r['width']} wide x {r['height']} high, "
             f"{r['num_params']:,} parameters ({r['weights']}), camera mode {r['camera_mode']!r}",
             f"threads: process CPUs {t['cpus']}; JAX {t['jax_backend']} ({t['jax_device']}), XLA_FLAGS="
             f"{t['xla_flags'] or '(unset)'}, matmul precision {t['matmul_precision']}"
             + (f"; torch {t['torch_threads']} intra-op / {t['torch_interop_threads']} inter-op threads"
                if "torch_threads" in t else ""),
             f"JAX compile: lower {r['jax']['lower_s']:.2f} s + compile {r['jax']['compile_s']:.2f} s; "
             f"first execution {r['jax']['first_exec_ms']:.0f} ms (untimed warm-up, not in the table)"]
    has_torch = "torch" in r
    if r["repeats"] > 1:
        lines.append(f"per frame: the minimum over {r['repeats']} timed streams on each side")
    lines.append("| frame | jax ms | torch ms | ratio torch/jax |" if has_torch else "| frame | jax ms |")
    lines.append("|---|---|---|---|" if has_torch else "|---|---|")
    for i, j in enumerate(r["jax"]["ms"]):
        if has_torch:
            lines.append(f"| {i} | {j:.1f} | {r['torch']['ms'][i]:.1f} | {r['ratio'][i]:.2f} |")
        else:
            lines.append(f"| {i} | {j:.1f} |")
    def mean1(x):
        return float(np.mean(x[1:] if len(x) > 1 else x))

    lines.append(f"JAX mean per frame excluding frame 0: {mean1(r['jax']['ms']):.1f} ms wall, "
                 f"{mean1(r['jax']['cpu_ms']):.1f} ms process CPU time")
    if has_torch:
        lines.append(f"torch mean per frame excluding frame 0: {mean1(r['torch']['ms']):.1f} ms wall, "
                     f"{mean1(r['torch']['cpu_ms']):.1f} ms process CPU time "
                     f"(warm-up inference on 2 frames: {r['torch']['warmup_s']:.2f} s, not in the table)")
        if r["mean_ratio_excl_frame0"] is not None:
            lines.append(f"mean ratio torch/jax excluding frame 0: {r['mean_ratio_excl_frame0']:.2f}")
        lines.append("parity jax vs torch, max|diff|/max|torch| over all frames: "
                     + ", ".join(f"{k} {v:.1e}" for k, v in r["parity"].items()))
    if "jax_bf16" in r:
        lines += _format_bf16(r)
    lines.append(f"peak RSS: {r['peak_rss_mb_after_jax']:.0f} MiB after the JAX run, {r['peak_rss_mb']:.0f} MiB "
                 "at the end (process maximum)")
    lines.append(f"load average (1, 5, 15 min) at the start: {r['loadavg_start']}, at the end: {r['loadavg_end']} "
                 "(wall times on a busy machine are inflated; CPU times much less so)")
    return "\n".join(lines)


def _format_bf16(r: dict) -> list[str]:
    """The bf16 modes beside float32: per-frame means (frames 1..) and each mode's error against its own f32."""
    def mean1(x):
        return float(np.mean(x[1:] if len(x) > 1 else x))

    rows = [("JAX float32", r["jax"]), ("JAX bf16", r["jax_bf16"])]
    if "torch_bf16" in r:
        rows += [("torch float32", r["torch"]), ("torch bf16 (aggregator autocast)", r["torch_bf16"])]
    base = mean1(r["torch"]["ms"]) if "torch" in r else None
    lines = ["bf16 modes (mean per frame excluding frame 0):",
             "| run | ms wall | ms CPU | torch f32 / run |" if base else "| run | ms wall | ms CPU |",
             "|---|---|---|---|" if base else "|---|---|---|"]
    for name, t in rows:
        cells = [name, f"{mean1(t['ms']):.1f}", f"{mean1(t['cpu_ms']):.1f}"]
        if base:
            cells.append(f"{base / mean1(t['ms']):.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    for key, label in (("jax_bf16_vs_f32", "JAX bf16 vs JAX f32"), ("torch_bf16_vs_f32", "torch bf16 vs torch f32")):
        if key in r:
            lines.append(f"{label}, max|diff|/max|f32|: " + ", ".join(f"{k} {v:.1e}" for k, v in r[key].items()))
    return lines


def pin_cpus(n: int) -> list[int]:
    """Restrict this process (and the threads it starts later: XLA's pool, torch's) to its first n CPUs."""
    cpus = sorted(os.sched_getaffinity(0))[:n]
    os.sched_setaffinity(0, cpus)
    return cpus


def breakdown_main(args) -> int:
    """``--breakdown``: the per-component table of one step (JAX, and upstream when its source is given)."""
    from evict3r_jax import model as model_lib
    from evict3r_jax.benchmarks import breakdown

    cfg = config_lib.preset(args.preset)
    config_lib.check_image_size(cfg, args.height, args.width)
    upstream_src = None if args.no_upstream else args.upstream_src
    torch_model = None
    if upstream_src:
        import torch

        torch.set_num_threads(args.threads)
        torch_model = build_upstream_model(upstream_src, cfg, args.seed)
        params = upstream_params(torch_model, cfg)
    else:
        params = model_lib.init_params(cfg, seed=args.seed)
    result = breakdown.run_breakdown(cfg, params, (args.height, args.width), args.frames, torch_model,
                                     repeats=max(args.repeats, 2), seed=args.seed)
    result["threads"] = thread_settings(args.threads)
    result["peak_rss_mb"] = peak_rss_mb()
    print(f"threads: {result['threads']}; peak RSS {result['peak_rss_mb']:.0f} MiB (both sides in one process)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="evict3r-jax benchmark", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="mid", choices=sorted(config_lib.PRESETS), help="model config (mid)")
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--upstream-src", default=os.environ.get("STREAMVGGT_SRC"),
                    help="upstream StreamVGGT src/ folder (default: $STREAMVGGT_SRC); times upstream inference too")
    ap.add_argument("--no-upstream", action="store_true", help="time JAX only even if STREAMVGGT_SRC is set")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads and CPUs to pin to (2)")
    ap.add_argument("--no-pin", action="store_true", help="do not restrict the process to --threads CPUs")
    ap.add_argument("--camera-mode", default="upstream", choices=["upstream", "per_iteration"])
    ap.add_argument("--repeats", type=int, default=1, help="timed streams per side; per frame the minimum (1)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    ap.add_argument("--bf16", action="store_true",
                    help="also time each side's bf16 mode (JAX --dtype bfloat16; upstream's aggregator under CPU "
                         "bf16 autocast) and report its difference from float32")
    ap.add_argument("--breakdown", action="store_true",
                    help="time each component of the step over a cache of FRAMES-1 frames on both sides, with "
                         "counted FLOPs and the rate its own matmul/conv shapes reach alone (benchmarks/breakdown.py)")
    args = ap.parse_args(argv)
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        pin_cpus(args.threads)  # before the JAX backend and torch start their thread pools
    if args.threads == 1 and "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        # One core for both sides: XLA's intra-op pool would otherwise time-slice two threads on it. The
        # backend starts on first use, so setting the flag here (before any computation) still takes effect.
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
    os.environ.setdefault("EVICT3R_CPU_THREADS", str(args.threads))  # the CPU attention kernel's threads too
    if args.breakdown:
        return breakdown_main(args)
    result = run_benchmark(config_lib.preset(args.preset), height=args.height, width=args.width,
                           frames=args.frames, seed=args.seed,
                           upstream_src=None if args.no_upstream else args.upstream_src, threads=args.threads,
                           camera_mode=args.camera_mode, repeats=args.repeats, bf16=args.bf16)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
