"""Eviction benchmark: KV-cache memory and per-frame latency against frames, with and without a budget.

    python -m evict3r_jax.benchmarks.cache                      # config.mid() at 518 wide x 392 high, 4 and 8 frames
    python -m evict3r_jax.benchmarks.cache --full               # frames 8,16,32,64, P 0.5,0.3,0.1 (an hour or more)
    python -m evict3r_jax.benchmarks.cache --exact-scores off   # ... and the cost of the statistic (policy window)
    python -m evict3r_jax.benchmarks.cache --ev-src SCRATCH/src --ev-frames 8,16   # ... and the official Evict3R code

Tables (every figure measured in this one run; ratios are against rows of the same run):
  1. Memory against frames for policy ``none`` (capacity = the stream length) and ``evict3r`` at
     ``Budget.fraction(P, horizon)`` for each P (horizon = the largest frame count unless ``--horizon``): the
     allocated cache (``cache.cache_bytes``), the cache in use (peak valid tokens over the stream, before eviction,
     times ``budgets.bytes_per_slot``) and the process peak RSS (``ru_maxrss``), with ratios to ``none``.
  2. Per-frame latency against frame index (bucketed) and its least-squares slope, for the largest frame count.
  3. With ``--ev-src``: the official Evict3R torch code (``StreamVGGT.inference(frames, eviction=True, P, temp)``,
     imported at run time from that path) against our ``evict3r_official`` policy with ``Budget.fraction(P, T)``,
     T = the stream length (the code's budget is P*T*L*N*alpha: the budgets are equal), on the same weights (the
     upstream model's seeded default initialisation, converted with ``weights_convert``) and the same frames;
     ``none`` against ``inference(frames, eviction=False)``.
  4. With ``--exact-scores off``: ``window`` (no statistic: the blocked attention skips its second, log-sum-exp
     pass) against ``evict3r`` at the same budgets and capacities: the cost of the exact statistic.
  5. With ``--sweep``: the ``--p`` budgets as one compiled program (``sweep.make_sweep_step``, policy ``evict3r``),
     in both of ``sweep.py``'s layouts (members: each at its own capacity; stacked: vmapped, every member at the
     largest budget's capacity), against each budget streamed alone, at the largest
     ``--ev-frames`` (or ``--frames``); with ``--ev-src`` the official code's runs of table 3 beside them.

Every configuration runs in a fresh subprocess (so its peak RSS is its own), one at a time, all pinned to the same
``--threads`` CPUs: XLA's CPU thread pool and torch's intra-op threads (``torch.set_num_threads``, one inter-op
thread) share those cores. A budget's allocation does not depend on the stream length, so one process per budget
runs the largest frame count and the figures at F frames are read after frame F-1 (the run of F frames is a
prefix of it: same program, same state); ``--separate-runs`` gives every (budget, F) its own process instead.
``none`` needs a capacity of F frames, so it runs once per F.

What is timed: each step from the call to ``block_until_ready`` of its outputs and the new state, frames made on
the host outside the timed region (and never kept: the JAX process holds one frame at a time). The step is
compiled before the stream (``lower`` + ``compile``, reported); frame 0 also carries first-execution overheads, so
means and slopes use frames 1.. only. torch: the time of frame i runs between the starts of consecutive
aggregator calls (a forward pre-hook), the last frame up to the return of ``inference``; the official code
takes the whole frame list up front and keeps every frame's outputs, both part of its peak RSS.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

# ------------------------------------------------------------------------------------------------------------------
# Small helpers (no JAX import: the torch child uses them too)
# ------------------------------------------------------------------------------------------------------------------

def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (ru_maxrss is KiB on Linux), in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """Resident set size now, in MiB (/proc/self/statm; falls back to the peak elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return peak_rss_mb()


def make_frame(i: int, height: int, width: int, seed: int) -> np.ndarray:
    """Frame i of the stream, [H, W, 3] float32 in [0, 1]: smooth random content (content does not change the
    cost), the same on every side for the same (i, seed)."""
    rng = np.random.default_rng([seed, i])
    lo = rng.uniform(0, 1, (max(2, height // 14), max(2, width // 14), 3)).astype(np.float32)
    rows = np.linspace(0, lo.shape[0] - 1, height).round().astype(int)
    cols = np.linspace(0, lo.shape[1] - 1, width).round().astype(int)
    noise = rng.uniform(-0.05, 0.05, (height, width, 3)).astype(np.float32)
    return np.clip(lo[rows][:, cols] + noise, 0.0, 1.0)


def code_version() -> dict:
    """The commit of the checkout, the package files changed from it, and a hash of the package's sources (to tell
    whether the code changed while the benchmark ran: every configuration imports it afresh)."""
    import hashlib

    pkg = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for dirpath, dirnames, filenames in sorted(os.walk(pkg)):
        dirnames.sort()
        for name in sorted(filenames):
            if name.endswith(".py"):
                with open(os.path.join(dirpath, name), "rb") as f:
                    digest.update(name.encode() + f.read())
    info = dict(sources_sha256=digest.hexdigest()[:16], commit=None, changed=[])
    try:
        git = lambda *a: subprocess.run(["git", "-C", pkg, *a], capture_output=True, text=True, timeout=20).stdout
        info["commit"] = git("rev-parse", "--short", "HEAD").strip() or None
        info["changed"] = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no", "--", pkg)
                           .splitlines()]
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _int_list(text: str) -> list[int]:
    return [int(x) for x in text.replace(" ", "").split(",") if x]


def _float_list(text: str) -> list[float]:
    return [float(x) for x in text.replace(" ", "").split(",") if x]


def slope(ms: list[float]) -> float:
    """Least-squares slope of latency against frame index over frames 1.. (ms per frame); 0 with < 3 frames."""
    y = np.asarray(ms[1:], np.float64)
    if len(y) < 2:
        return 0.0
    x = np.arange(1, len(ms), dtype=np.float64)
    return float(np.polyfit(x, y, 1)[0])


def mean_after_first(ms: list[float]) -> float:
    return float(np.mean(ms[1:] if len(ms) > 1 else ms))


# ------------------------------------------------------------------------------------------------------------------
# Parameters shared with the children
# ------------------------------------------------------------------------------------------------------------------

def save_params(params: dict, path: str) -> None:
    import jax

    flat = {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(params)[0]}
    np.savez(path, **flat)


def load_params(path: str, cfg) -> dict:
    """Params saved by ``save_params``, in the tree of ``model.abstract_params(cfg)`` (shapes checked)."""
    import jax

    from evict3r_jax import model

    abstract = model.abstract_params(cfg)
    with np.load(path) as npz:
        def leaf(p, a):
            v = npz[jax.tree_util.keystr(p)]
            if v.shape != tuple(a.shape):
                raise ValueError(f"saved parameter {jax.tree_util.keystr(p)} has shape {v.shape}, want {a.shape}")
            return v.astype(a.dtype, copy=False)

        return jax.tree_util.tree_map_with_path(leaf, abstract)


def make_params(cfg, seed: int, ev_src: str | None, workdir: str) -> tuple[str, str | None, str]:
    """Write the JAX params (and, with ``ev_src``, the torch state dict) to ``workdir``.

    Without ``ev_src``: ``model.init_params(cfg, seed)``. With it: the upstream model of the config with torch's
    seeded default initialisation (``benchmark.build_upstream_model``), converted with ``weights_convert``.
    """
    params_path = os.path.join(workdir, "params.npz")
    if ev_src is None:
        from evict3r_jax import model

        save_params(model.init_params(cfg, seed), params_path)
        return params_path, None, f"model.init_params(seed={seed})"
    from evict3r_jax.benchmarks import streaming as benchmark

    with contextlib.redirect_stdout(sys.stderr):
        torch_model = benchmark.build_upstream_model(ev_src, cfg, seed)
    params = benchmark.upstream_params(torch_model, cfg)
    save_params(params, params_path)
    sd_path = os.path.join(workdir, "torch_state_dict.npz")
    np.savez(sd_path, **{k: v.detach().cpu().numpy() for k, v in torch_model.state_dict().items()})
    return params_path, sd_path, (f"upstream default init (torch seed {seed}) from {ev_src}, converted with "
                                  "weights_convert; identical on both sides")


# ------------------------------------------------------------------------------------------------------------------
# Children
# ------------------------------------------------------------------------------------------------------------------

def child_jax(spec: dict) -> dict:
    """Stream ``spec['frames']`` frames through the jitted step of one policy/budget; per-frame figures."""
    import jax
    import jax.numpy as jnp

    from evict3r_jax import budgets, cache, config, hardware, stream

    rss_imports = current_rss_mb()
    cfg = config.preset(spec["preset"])
    h, w = spec["height"], spec["width"]
    from evict3r_jax import model

    dtype = jnp.dtype(spec.get("dtype", "float32"))
    params = load_params(spec["params"], cfg)
    params = jax.device_put(params if dtype == jnp.float32 else model.cast_params(params, dtype))
    members = spec.get("sweep")  # budget specs: one program stepping every budget (sweep.make_sweep_step)
    if members:
        from evict3r_jax import sweep

        state = sweep.init_sweep(cfg, (h, w), spec["policy"], [budgets.Budget(**b) for b in members],
                                 temp=spec["temp"], headroom=spec["headroom"], dtype=dtype,
                                 layout=spec.get("sweep_layout", "auto"))
        step_fn = sweep.make_sweep_step(cfg, spec["policy"])
        parts = [cache.cache_bytes(sweep.unstack(state, i)) for i in range(sweep.size(state))]
        alloc = {k: sum(part[k] for part in parts) for k in parts[0]}
        capacity = max(sweep.capacities(state))
        one = sweep.unstack(state, 0)
    else:
        budget = None if spec["budget"] is None else budgets.Budget(**spec["budget"])
        state = stream.init_state(cfg, (h, w), spec.get("capacity_frames"), policy=spec["policy"], budget=budget,
                                  temp=spec["temp"], headroom=spec["headroom"], dtype=dtype)
        step_fn = stream.make_step(cfg, policy=spec["policy"])
        alloc = cache.cache_bytes(state)
        capacity = int(state.kv.valid.shape[-1])
        one = state
    bps = budgets.bytes_per_slot(cfg, one.kv.dtype, one.eviction.cum.dtype)
    kv_bytes_per_token = 2 * cfg.num_heads * cfg.head_dim * jnp.dtype(one.kv.dtype).itemsize
    frame0 = jax.device_put(make_frame(0, h, w, spec["seed"]))
    t0 = time.perf_counter()
    lowered = step_fn.lower(params, state, frame0)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    del lowered, frame0
    hardware.release_free_heap()  # as the tool does after compiling (runner/pipeline.py)
    rss_compiled, peak_compiled = current_rss_mb(), peak_rss_mb()
    rec = dict(ms=[], cpu_ms=[], valid=[], valid_before=[], evicted=[], clipped=[], overflow=[], rss=[], peak_rss=[],
               pose_enc=[])
    for i in range(spec["frames"]):
        frame = jax.device_put(make_frame(i, h, w, spec["seed"]))
        jax.block_until_ready(frame)
        s, c = time.perf_counter(), time.process_time()
        out, state = compiled(params, state, frame)
        jax.block_until_ready((out, state))
        rec["ms"].append(1e3 * (time.perf_counter() - s))
        rec["cpu_ms"].append(1e3 * (time.process_time() - c))
        st = jax.device_get(out["stats"])
        rec["overflow"].append(bool(np.asarray(st["overflow"]).any()))
        if not members:  # per-layer figures of one stream (a sweep's have a leading member axis)
            rec["valid"].append(np.asarray(st["valid_tokens"]).tolist())
            rec["valid_before"].append(np.asarray(st["valid_before_eviction"]).tolist())
            rec["evicted"].append(np.asarray(st.get("evicted", np.zeros(cfg.depth, int))).tolist())
            rec["clipped"].append(int(np.asarray(st.get("clipped", 0)).sum()))
        if spec.get("record_outputs"):
            rec["pose_enc"].append(np.asarray(out["pose_enc"], np.float64).tolist())
        del out, frame
        rec["rss"].append(current_rss_mb())
        rec["peak_rss"].append(peak_rss_mb())
    return dict(kind="jax", policy=spec["policy"], budget=spec.get("budget"), sweep=members, frames=spec["frames"],
                sweep_layout=(sweep.resolve_layout(spec.get("sweep_layout", "auto")) if members else None),
                capacity=capacity,
                tokens_per_frame=cfg.tokens_per_frame(h, w), depth=cfg.depth, bytes_per_slot=int(bps),
                kv_bytes_per_token=int(kv_bytes_per_token), alloc_bytes={k: int(v) for k, v in alloc.items()},
                lower_s=t1 - t0, compile_s=t2 - t1, rss_after_imports=rss_imports, rss_after_compile=rss_compiled,
                peak_rss_after_compile=peak_compiled, jax_device=str(jax.devices()[0]), **rec)


def child_torch(spec: dict) -> dict:
    """The official Evict3R code's ``inference`` over the frames (eviction with P, or without when P is None)."""
    import torch

    torch.set_num_threads(spec["threads"])
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    from evict3r_jax import config
    from evict3r_jax.benchmarks import streaming as benchmark

    rss_imports = current_rss_mb()
    cfg = config.preset(spec["preset"])
    h, w, n = spec["height"], spec["width"], spec["frames"]
    with contextlib.redirect_stdout(sys.stderr):
        model = benchmark.build_upstream_model(spec["ev_src"], cfg, spec["weights_seed"])
    with np.load(spec["state_dict"]) as npz:
        model.load_state_dict({k: torch.from_numpy(npz[k]) for k in npz.files}, strict=True)
    views = [{"img": torch.from_numpy(np.ascontiguousarray(make_frame(i, h, w, spec["seed"]).transpose(2, 0, 1)))[None]}
             for i in range(n)]
    starts, cpu, rss, peak, lengths_after, kv_bytes = [], [], [], [], [], []

    def pre_hook(mod, args, kwargs):
        if starts:  # the state at the end of the previous frame (after its eviction)
            rss.append(current_rss_mb())
            peak.append(peak_rss_mb())
            pkv = kwargs.get("past_key_values")
            lengths_after.append([int(x[0].shape[2]) if x is not None else 0 for x in pkv] if pkv else [])
        starts.append(time.perf_counter())
        cpu.append(time.process_time())

    def fwd_hook(mod, args, kwargs, out):
        pkv = out[2] if isinstance(out, tuple) and len(out) == 4 else None
        if pkv:  # the cache with this frame appended, before its eviction: the largest it gets
            kv_bytes.append(int(sum(x[0].nbytes + x[1].nbytes for x in pkv if x is not None)))

    handles = [model.aggregator.register_forward_pre_hook(pre_hook, with_kwargs=True),
               model.aggregator.register_forward_hook(fwd_hook, with_kwargs=True)]
    rss_model = current_rss_mb()
    try:
        with torch.no_grad(), open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
            if spec["P"] is None:
                res = model.inference(views, eviction=False)
            else:
                res = model.inference(views, eviction=True, P=spec["P"], temp=spec["temp"])
            end, cpu_end = time.perf_counter(), time.process_time()
    finally:
        for hd in handles:
            hd.remove()
    rss.append(current_rss_mb())
    peak.append(peak_rss_mb())
    bounds, cpu_bounds = starts + [end], cpu + [cpu_end]
    return dict(kind="torch", P=spec["P"], temp=spec["temp"], frames=n,
                ms=[1e3 * (bounds[i + 1] - bounds[i]) for i in range(n)],
                cpu_ms=[1e3 * (cpu_bounds[i + 1] - cpu_bounds[i]) for i in range(n)], rss=rss, peak_rss=peak,
                lengths_after=lengths_after, kv_bytes=kv_bytes, rss_after_imports=rss_imports,
                rss_after_model=rss_model, torch_threads=torch.get_num_threads(),
                torch_interop_threads=torch.get_num_interop_threads(), torch_version=torch.__version__,
                pose_enc=[r["camera_pose"][0].double().tolist() for r in res.ress])


def run_child(spec: dict, workdir: str, label: str, log=print) -> dict:
    """Run one configuration in a fresh interpreter; returns its result (raises with its stderr on failure)."""
    idx = len([f for f in os.listdir(workdir) if f.startswith("spec_")])
    spec_path = os.path.join(workdir, f"spec_{idx:03d}.json")
    out_path = os.path.join(workdir, f"result_{idx:03d}.json")
    with open(spec_path, "w") as f:
        json.dump(dict(spec, out=out_path), f)
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "evict3r_jax.benchmarks.cache", "--child", spec_path],
                          env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{label} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    with open(out_path) as f:
        result = json.load(f)
    result["wall_s"] = wall
    log(f"  {label}: {wall:.0f} s", file=sys.stderr, flush=True)
    return result


# ------------------------------------------------------------------------------------------------------------------
# The benchmark
# ------------------------------------------------------------------------------------------------------------------

def _budget_spec(p: float, horizon: int) -> dict:
    return dict(kind="fraction", value=float(p), horizon_frames=int(horizon))


def _at(run: dict, frames: int) -> dict:
    """A run's memory figures for its first ``frames`` frames."""
    k = frames - 1
    bps, per_tok = run["bytes_per_slot"], run["kv_bytes_per_token"]
    peak_valid = max(sum(v) for v in run["valid_before"][: k + 1])
    return dict(alloc_mb=sum(run["alloc_bytes"].values()) / 2**20, used_mb=peak_valid * bps / 2**20,
                used_kv_mb=peak_valid * per_tok / 2**20, peak_rss_mb=run["peak_rss"][k], rss_mb=run["rss"][k],
                valid_end=run["valid"][k])


def run_all(args, log=print) -> dict:
    from evict3r_jax import budgets, config

    cfg = config.preset(args.preset)
    h, w = args.height, args.width
    n = cfg.tokens_per_frame(h, w)
    frames = sorted(set(args.frames))
    horizon = args.horizon or max(frames)
    workdir = args.workdir or tempfile.mkdtemp(prefix="bench_eviction_")
    os.makedirs(workdir, exist_ok=True)
    t_all = time.perf_counter()
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    version_start = code_version()
    result = dict(preset=args.preset, height=h, width=w, tokens_per_frame=n, frames=frames, horizon=horizon,
                  p=args.p, temp=args.temp, headroom=args.headroom, threads=args.threads, seed=args.seed,
                  dtype=args.dtype,
                  cpus=sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None)
    try:
        t = time.perf_counter()
        params_path, sd_path, weights = make_params(cfg, args.seed, args.ev_src, workdir)
        result["weights"], result["params_s"] = weights, time.perf_counter() - t
        base = dict(preset=args.preset, height=h, width=w, seed=args.seed + 1, params=params_path, temp=args.temp,
                    headroom=args.headroom, dtype=args.dtype)
        runs: dict = {"none": {}, "evict3r": {}, "window": {}, "official": {}}

        def require_frame0(p, of_frames, knob):  # a clear error before any child runs, not a child's traceback
            plan = budgets.plan_cache(cfg, (h, w), budgets.Budget.fraction(p, of_frames), headroom=args.headroom)
            if plan.budget_per_layer < n:
                raise SystemExit(f"P={p} of {of_frames} frames is {plan.budget_per_layer:.0f} tokens per layer, "
                                 f"below the {n} hard-protected tokens of frame 0; raise P or {knob}")

        if not (args.ev_only or args.sweep_only):
            for f in frames:
                runs["none"][f] = run_child(dict(base, policy="none", budget=None, capacity_frames=f, frames=f),
                                            workdir, f"none, {f} frames", log)
            policies = ["evict3r"] + (["window"] if args.exact_scores == "off" else [])
            for pol in policies:
                for p in args.p:
                    if pol == "evict3r":
                        require_frame0(p, horizon, "--horizon")
                    spec = dict(base, policy=pol, budget=_budget_spec(p, horizon))
                    if args.separate_runs:
                        runs[pol][p] = {f: run_child(dict(spec, frames=f), workdir, f"{pol} P={p}, {f} frames", log)
                                        for f in frames}
                    else:
                        one = run_child(dict(spec, frames=max(frames)), workdir,
                                        f"{pol} P={p}, {max(frames)} frames", log)
                        runs[pol][p] = {f: one for f in frames}
        if args.ev_src and not args.sweep_only:
            for f in sorted(set(args.ev_frames or frames)):
                for p in [None] + list(args.p):
                    label = "none" if p is None else f"P={p}"
                    jx = run_child(dict(base, policy="none" if p is None else "evict3r_official",
                                        budget=None if p is None else _budget_spec(p, f),
                                        capacity_frames=f if p is None else None, frames=f, record_outputs=True),
                                   workdir, f"official comparison, jax {label}, {f} frames", log)
                    th = run_child(dict(kind="torch", preset=args.preset, height=h, width=w, seed=args.seed + 1,
                                        frames=f, P=p, temp=args.temp, ev_src=args.ev_src, state_dict=sd_path,
                                        weights_seed=args.seed, threads=args.threads),
                                   workdir, f"official comparison, torch {label}, {f} frames", log)
                    runs["official"][(f, p)] = (jx, th)
        if args.sweep:  # table 5: one program over the --p budgets against each budget's own stream
            f = max(args.ev_frames or frames)
            for p in args.p:
                require_frame0(p, f, "--frames")
            members = [_budget_spec(p, f) for p in args.p]
            runs["sweep"] = dict(
                frames=f,
                singles={p: run_child(dict(base, policy="evict3r", budget=b, frames=f), workdir,
                                      f"sweep comparison, evict3r P={p} alone, {f} frames", log)
                         for p, b in zip(args.p, members)},
                **{layout: run_child(dict(base, policy="evict3r", sweep=members, sweep_layout=layout, frames=f),
                                     workdir, f"sweep comparison, evict3r P={','.join(map(str, args.p))} in one "
                                              f"program ({layout} layout), {f} frames", log)
                   for layout in SWEEP_LAYOUTS})
        result["runs"] = runs
        result["total_s"] = time.perf_counter() - t_all
        result["loadavg"] = dict(start=load_start, end=os.getloadavg() if load_start else None)
        result["code"] = dict(start=version_start, end=code_version())
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(workdir, ignore_errors=True)
    return result


# ------------------------------------------------------------------------------------------------------------------
# Tables
# ------------------------------------------------------------------------------------------------------------------

def _budget_label(run: dict) -> str:
    b = run["budget"]
    if b is None:
        return "-"
    tokens = b["value"] * b["horizon_frames"] * run["tokens_per_frame"]
    return f"fraction({b['value']:g}, {b['horizon_frames']}) = {tokens:.0f} tok/layer"


def _mb(x: float) -> str:
    return f"{x:.1f}" if x >= 100 else f"{x:.3g}"


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b else "-"


def _buckets(ms: list[float], count: int = 4) -> list[tuple[str, float]]:
    out = [("0", ms[0])]
    idx = np.arange(1, len(ms))
    for part in np.array_split(idx, min(count, len(idx))) if len(idx) else []:
        name = f"{part[0]}" if len(part) == 1 else f"{part[0]}-{part[-1]}"
        out.append((name, float(np.mean([ms[i] for i in part]))))
    return out


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def format_report(r: dict) -> str:
    runs = r["runs"]
    frames, n = r["frames"], r["tokens_per_frame"]
    any_run = next(iter(runs["none"].values()), None) or next(
        (jx for jx, _ in runs["official"].values()), None)
    lines = [f"Eviction benchmark: preset {r['preset']} at {r['width']} wide x {r['height']} high, N = {n} tokens "
             f"per frame; weights: {r['weights']}; temp {r['temp']:g}, headroom {r['headroom']:g}"
             + ("; OUR SIDE IN BF16 (the bf16 mode: bf16 matmuls and cache), the torch side float32"
                if r.get("dtype", "float32") != "float32" else "")]
    if any_run is not None:
        lines.append(f"threads: every configuration in its own process, one at a time, pinned to CPUs {r['cpus']}: "
                     f"XLA's CPU pool ({any_run['jax_device']}) and, for the official code, torch with "
                     f"{r['threads']} intra-op / 1 inter-op threads, on the same {len(r['cpus'] or [])} cores")
    code = r.get("code")
    if code:
        v0, v1 = code["start"], code["end"]
        lines.append(f"code: commit {v0['commit'] or '?'}" + (f" with changes in {', '.join(v0['changed'])}"
                                                              if v0["changed"] else "")
                     + f"; package sources sha256 {v0['sources_sha256']}")
        if v1["sources_sha256"] != v0["sources_sha256"]:
            lines.append(f"WARNING: the package sources changed during the run ({v0['sources_sha256']} -> "
                         f"{v1['sources_sha256']}): configurations run later imported other code; rerun to compare")
    la = r.get("loadavg") or {}
    if la.get("start"):
        ncpu = len(r["cpus"] or []) or os.cpu_count()
        busy = max(la["start"][0], la["end"][0]) > ncpu
        lines.append(f"load average (1 min) {la['start'][0]:.1f} at the start, {la['end'][0]:.1f} at the end, on "
                     f"{ncpu} CPUs" + ("; the machine was busy with other work: wall-clock times include waiting "
                                       "for a CPU, the CPU-time columns (process user + system time) much less so"
                                       if busy else ""))
    if runs["none"]:
        lines += ["", f"1. Memory against frames (policy none: capacity = the stream length; evict3r: "
                      f"Budget.fraction(P, {r['horizon']}), capacity ceil(headroom*B)+N, above 1024 rounded up to "
                      "whole 1024-slot key blocks). alloc = cache.cache_bytes (KV + metadata + scores + camera "
                      "cache); used = peak valid tokens over the stream (before eviction, incoming frame included) "
                      "x bytes per slot; peak RSS = ru_maxrss of the configuration's process (XLA compilation "
                      "included). Ratios: to none at the same frame count."]
        rows = []
        for f in frames:
            none = _at(runs["none"][f], f)
            rows.append(["none", "-", str(runs["none"][f]["capacity"]), str(f), _mb(none['alloc_mb']), "1.00",
                         _mb(none['used_mb']), "1.00", f"{none['peak_rss_mb']:.0f}", "1.00"])
            for p, by_f in runs["evict3r"].items():
                run = by_f[f]
                m = _at(run, f)
                rows.append(["evict3r", _budget_label(run), str(run["capacity"]), str(f), _mb(m['alloc_mb']),
                             _ratio(m["alloc_mb"], none["alloc_mb"]), _mb(m['used_mb']),
                             _ratio(m["used_mb"], none["used_mb"]), f"{m['peak_rss_mb']:.0f}",
                             _ratio(m["peak_rss_mb"], none["peak_rss_mb"])])
        lines += _table(["policy", "budget", "capacity slots/layer", "frames", "alloc MiB", "alloc/none", "used MiB",
                         "used/none", "peak RSS MiB", "RSS/none"], rows)
        notes = []
        for f in frames:
            run = runs["none"][f]
            notes.append(f"none {f} frames: RSS after compile {run['rss_after_compile']:.0f} MiB (imports "
                         f"{run['rss_after_imports']:.0f}), compile {run['compile_s']:.1f} s")
        for p, by_f in runs["evict3r"].items():
            run = by_f[max(frames)]
            drift = run["rss"][-1] - run["rss"][min(1, len(run["rss"]) - 1)]
            clipped = sum(run["clipped"])
            notes.append(f"evict3r P={p:g}: RSS after compile {run['rss_after_compile']:.0f} MiB, current RSS "
                         f"{run['rss'][0]:.0f} after frame 0 -> {run['rss'][-1]:.0f} after frame {run['frames'] - 1} "
                         f"(drift after frame 1: {drift:+.1f} MiB); valid tokens per layer at the end "
                         f"{run['valid'][-1]}; clipped {clipped}; compile {run['compile_s']:.1f} s")
        lines += [""] + ["  " + x for x in notes]

        fmax = max(frames)
        lines += ["", f"2. Per-frame latency against frame index, {fmax} frames (ms; frame 0 includes first-execution "
                      "overheads; slope = least squares over frames 1.., growth = slope x frames / mean)"]
        rows = []
        series = [("none", "-", runs["none"][fmax])] + [("evict3r", _budget_label(by[fmax]), by[fmax])
                                                        for by in runs["evict3r"].values()]
        series += [("window", _budget_label(by[fmax]), by[fmax]) for by in runs["window"].values()]
        header = None
        for name, label, run in series:
            b = _buckets(run["ms"])
            if header is None:
                header = (["policy", "budget"] + [f"frame {k}" if "-" not in k else f"frames {k}" for k, _ in b]
                          + ["mean 1..", "slope ms/frame", "growth over stream", "CPU ms mean 1..", "CPU slope",
                             "CPU growth"])
            mean, cmean = mean_after_first(run["ms"]), mean_after_first(run["cpu_ms"])
            s, cs = slope(run["ms"]), slope(run["cpu_ms"])
            rows.append([name, label] + [f"{v:.0f}" for _, v in b] + [
                f"{mean:.0f}", f"{s:+.1f}", f"{100 * s * (run['frames'] - 1) / mean:+.1f}%", f"{cmean:.0f}",
                f"{cs:+.1f}", f"{100 * cs * (run['frames'] - 1) / cmean:+.1f}%"])
        lines += _table(header, rows)
        if len(frames) > 1:
            means = [(f, mean_after_first(runs["none"][f]["ms"]), mean_after_first(runs["none"][f]["cpu_ms"]))
                     for f in frames]
            lines.append("none, mean ms (CPU ms) per frame (1..) by stream length: " + ", ".join(
                f"{f} frames {m:.0f} ({c:.0f})" for f, m, c in means) + f" (x{means[-1][1] / means[0][1]:.2f} "
                f"(x{means[-1][2] / means[0][2]:.2f}) from {means[0][0]} to {means[-1][0]})")

    if runs["window"]:
        lines += ["", "4. Cost of the exact statistic (second, log-sum-exp pass of layers.blocked_attention): evict3r "
                      "(statistic on) against window (no statistic; newest frames kept, frame 0 anchored) at the same "
                      f"budget and capacity, {max(frames)} frames, mean ms per frame over frames 1.."]
        rows = []
        for p, by_f in runs["evict3r"].items():
            if p not in runs["window"]:
                continue
            e, wd = by_f[max(frames)], runs["window"][p][max(frames)]
            me, mw = mean_after_first(e["ms"]), mean_after_first(wd["ms"])
            ce, cw = mean_after_first(e["cpu_ms"]), mean_after_first(wd["cpu_ms"])
            rows.append([_budget_label(e), str(e["capacity"]), f"{me:.0f}", f"{mw:.0f}", f"{me / mw:.2f}",
                         f"{ce:.0f}", f"{cw:.0f}", f"{ce / cw:.2f}"])
        lines += _table(["budget", "capacity slots/layer", "evict3r ms (statistic)", "window ms (none)",
                         "ratio with/without", "evict3r CPU ms", "window CPU ms", "CPU ratio"], rows)

    if runs["official"]:
        th0 = next(iter(runs["official"].values()))[1]
        lines += ["", f"3. The official Evict3R code (torch {th0['torch_version']}, {th0['torch_threads']} intra-op / "
                      f"{th0['torch_interop_threads']} inter-op threads) against ours (evict3r_official, "
                      "Budget.fraction(P, T), T = frames) on the same weights and frames; none = "
                      "inference(eviction=False) against policy none with capacity T. Means over frames 1..; "
                      "ratios torch/jax."]
        rows, mem_rows = [], []
        for (f, p), (jx, th) in sorted(runs["official"].items(), key=lambda kv: (kv[0][0], -1 if kv[0][1] is None
                                                                                   else -kv[0][1])):
            label = "none" if p is None else f"P={p:g}"
            mt, mj = mean_after_first(th["ms"]), mean_after_first(jx["ms"])
            ct, cj = mean_after_first(th["cpu_ms"]), mean_after_first(jx["cpu_ms"])
            rows.append([str(f), label, str(jx["capacity"]), f"{mt:.0f}", f"{mj:.0f}", f"{mt / mj:.2f}",
                         f"{slope(th['ms']):+.1f}", f"{slope(jx['ms']):+.1f}", f"{ct:.0f}", f"{cj:.0f}",
                         f"{ct / cj:.2f}"])
            lt = [x for x in th["lengths_after"] if x]
            lj = jx["valid"][: len(lt)]
            agree = sum(a == b for x, y in zip(lt, lj) for a, b in zip(x, y))
            total = sum(len(x) for x in lt)
            maxdiff = max((abs(a - b) for x, y in zip(lt, lj) for a, b in zip(x, y)), default=0)
            pose_t, pose_j = np.asarray(th["pose_enc"]), np.asarray(jx["pose_enc"])
            pose_err = float(np.abs(pose_t - pose_j).max() / max(np.abs(pose_t).max(), 1e-30))
            used_kv = max(sum(v) for v in jx["valid_before"]) * jx["kv_bytes_per_token"] / 2**20
            mem_rows.append([str(f), label, f"{th['peak_rss'][-1]:.0f}", f"{jx['peak_rss'][-1]:.0f}",
                             _ratio(th["peak_rss"][-1], jx["peak_rss"][-1]), _mb(max(th["kv_bytes"]) / 2**20),
                             _mb(used_kv), _mb(jx["alloc_bytes"]["kv_keys_values"] / 2**20),
                             f"{agree}/{total} (max diff {maxdiff})", f"{pose_err:.1e}"])
        lines += _table(["frames", "budget", "jax capacity", "torch ms/frame", "jax ms/frame", "latency torch/jax",
                         "torch slope ms/frame", "jax slope ms/frame", "torch CPU ms", "jax CPU ms",
                         "CPU torch/jax"], rows)
        lines.append("")
        lines += _table(["frames", "budget", "torch peak RSS MiB", "jax peak RSS MiB", "RSS torch/jax",
                         "torch peak K+V MiB", "jax used K+V MiB", "jax allocated K+V MiB",
                         "cache lengths equal (frame x layer)", "pose_enc max rel diff"], mem_rows)
        lines.append("  cache lengths: the code's per-layer cache after each frame's eviction (frames 0..T-2) against "
                     "our valid tokens; torch peak K+V: its cache with the frame appended; torch RSS includes the "
                     "frame list and every frame's outputs, which inference() keeps.")
    if "sweep" in runs:
        lines += [""] + _sweep_table(runs["sweep"], runs["official"])
    lines.append("")
    lines.append(f"total wall time {r['total_s']:.0f} s (parameters {r['params_s']:.0f} s)")
    return "\n".join(lines)


SWEEP_LAYOUTS = ("members", "stacked")  # table 5 runs both (sweep.py)


def _sweep_table(sw: dict, official: dict) -> list[str]:
    """Table 5: the sweep program, in both layouts, against each budget's own stream (and the official code's
    runs, if any)."""
    f, singles = sw["frames"], sw["singles"]
    lines = [f"5. Budget sweep: P = {', '.join(f'{p:g}' for p in singles)} in one compiled program (policy "
             f"evict3r), in the members layout (each member its own plan's capacity, stepped one after another) and "
             f"the stacked layout (jax.vmap; every member at the largest plan's capacity), against each budget "
             f"streamed alone, {f} frames, mean ms per frame over frames 1..; each in its own process."]
    rows = []
    ths = [official.get((f, p), (None, None))[1] for p in singles]  # the official code's run per budget, if any
    for (p, run), th in zip(singles.items(), ths):
        rows.append([f"P={p:g} alone", str(run["capacity"]), f"{mean_after_first(run['ms']):.0f}",
                     f"{mean_after_first(run['cpu_ms']):.0f}", f"{run['peak_rss'][-1]:.0f}",
                     f"{mean_after_first(th['ms']):.0f}" if th else "-"])
    sum_ms = sum(mean_after_first(r["ms"]) for r in singles.values())
    sum_cpu = sum(mean_after_first(r["cpu_ms"]) for r in singles.values())
    sum_th = sum(mean_after_first(t["ms"]) for t in ths) if all(ths) else None
    rows.append(["sum of the budgets alone", "-", f"{sum_ms:.0f}", f"{sum_cpu:.0f}", "-",
                 f"{sum_th:.0f}" if sum_th else "-"])
    layouts = [layout for layout in SWEEP_LAYOUTS if layout in sw]
    for layout in layouts:
        one = sw[layout]
        capacity = "own" if layout == "members" else str(one["capacity"])
        rows.append([f"sweep, {layout} layout", capacity, f"{mean_after_first(one['ms']):.0f}",
                     f"{mean_after_first(one['cpu_ms']):.0f}", f"{one['peak_rss'][-1]:.0f}", "-"])
    lines += _table(["run", "capacity slots/layer", "ms/frame", "CPU ms/frame", "peak RSS MiB",
                     "official code ms/frame (table 3)"], rows)
    largest = max(singles.values(), key=lambda r: mean_after_first(r["cpu_ms"]))
    for layout in layouts:
        ms, cpu = mean_after_first(sw[layout]["ms"]), mean_after_first(sw[layout]["cpu_ms"])
        lines.append(f"  {layout}: sweep / the costliest budget alone: {ms / mean_after_first(largest['ms']):.2f} by "
                     f"wall, {cpu / mean_after_first(largest['cpu_ms']):.2f} by CPU; sweep / sum of the budgets "
                     f"alone: {ms / sum_ms:.2f} by wall, {cpu / sum_cpu:.2f} by CPU"
                     + (f"; the official code's runs summed / sweep: {sum_th / ms:.2f} by wall" if sum_th else ""))
    return lines


def _jsonable(r: dict) -> dict:
    """The results with one copy of every run (a budget's run serves every frame count)."""
    runs, flat, seen = r["runs"], [], set()
    for f, v in runs["none"].items():
        flat.append(dict(v, table="memory"))
    for pol in ("evict3r", "window"):
        for p, by in runs[pol].items():
            for v in by.values():
                if id(v) not in seen:
                    seen.add(id(v))
                    flat.append(dict(v, table="memory" if pol == "evict3r" else "exact_scores"))
    for (f, p), (jx, th) in runs["official"].items():
        flat += [dict(jx, table="official"), dict(th, table="official")]
    if "sweep" in runs:
        flat += [dict(v, table="sweep") for v in runs["sweep"]["singles"].values()]
        flat += [dict(runs["sweep"][layout], table="sweep") for layout in SWEEP_LAYOUTS if layout in runs["sweep"]]
    return dict(r, runs=flat)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evict3r_jax.benchmarks.cache",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--preset", default="mid", help="model config (mid)")
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--frames", type=_int_list, default=[4, 8],
                    help="frame counts for tables 1-2 (4,8: about 4 min on 2 idle CPUs; --full for 8,16,32,64)")
    ap.add_argument("--p", type=_float_list, default=[0.5, 0.3, 0.2],
                    help="budget fractions P of Budget.fraction(P, horizon) (0.5,0.3,0.2)")
    ap.add_argument("--horizon", type=int, default=None, help="T of the budgets in tables 1, 2, 4 (max of --frames)")
    ap.add_argument("--full", action="store_true", help="frames 8,16,32,64 and P 0.5,0.3,0.1 (the issue's table)")
    ap.add_argument("--temp", type=float, default=1.5, help="allocation temperature, both sides (1.5)")
    ap.add_argument("--headroom", type=float, default=1.5, help="capacity headroom over the budget (1.5)")
    ap.add_argument("--exact-scores", choices=["on", "off"], default="on",
                    help="off: also run policy window (no statistic) at the same budgets, table 4")
    ap.add_argument("--ev-src", default=None,
                    help="src/ of StreamVGGT with the five Evict3R files applied: table 3 (official code)")
    ap.add_argument("--ev-frames", type=_int_list, default=None, help="frame counts for table 3 (--frames)")
    ap.add_argument("--ev-only", action="store_true", help="with --ev-src: table 3 only")
    ap.add_argument("--sweep", action="store_true",
                    help="table 5: the --p budgets in one program (sweep.make_sweep_step, policy evict3r; both "
                         "layouts) "
                         "against each budget alone, at the largest --ev-frames (or --frames); with --ev-src also "
                         "against the official code's runs of table 3")
    ap.add_argument("--sweep-only", action="store_true", help="table 5 only (implies --sweep)")
    ap.add_argument("--separate-runs", action="store_true", help="a process per (budget, frames), not per budget")
    ap.add_argument("--threads", type=int, default=2, help="CPUs to pin to and torch intra-op threads (2)")
    ap.add_argument("--no-pin", action="store_true", help="do not restrict the processes to --threads CPUs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default=None, help="keep parameters, specs and per-run results here")
    ap.add_argument("--keep", action="store_true", help="keep the temporary work folder")
    ap.add_argument("--json", help="also write the results to this JSON file")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                    help="our side's dtype (bfloat16: the bf16 mode; the torch side stays float32)")
    args = ap.parse_args(argv)

    if args.child:
        with open(args.child) as f:
            spec = json.load(f)
        res = child_torch(spec) if spec.get("kind") == "torch" else child_jax(spec)
        with open(spec["out"], "w") as f:
            json.dump(res, f)
        return 0
    if args.full:
        args.frames, args.p = [8, 16, 32, 64], [0.5, 0.3, 0.1]
    if args.ev_only and not args.ev_src:
        ap.error("--ev-only needs --ev-src")
    args.sweep = args.sweep or args.sweep_only
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: args.threads])  # children inherit it
    os.environ.setdefault("EVICT3R_CPU_THREADS", str(args.threads))  # and the CPU attention kernel's threads
    result = run_all(args)
    text = format_report(result)
    print(text)
    result["report"] = text
    if args.json:
        with open(args.json, "w") as f:
            json.dump(_jsonable(result), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
