"""Evict3R's claim measured with the trained model: accuracy against cache memory, per policy, on held-out
generated sequences.

    python -m evict3r_jax.train.claim --sequences 8 --frames 64 --out runs/claim   # shipped weights
    python -m evict3r_jax.train.claim --from runs/claim/claim.json --plot docs/claim.png   # re-plot, no run

Every sequence (held-out seeds, the whole camera path over ``frames`` frames) is streamed once with the full
cache (policy ``none``) and, per policy, once through one batched sweep of every budget P (``sweep.init_sweep`` +
``sweep.make_sweep_step``: one compiled step; ``Budget.fraction(P, T)`` with the sequence's T, as the
eval runner does). Per method: depth Abs Rel and delta < 1.25 (one L1 scale per sequence), ATE (Sim(3)) as a
percentage of the path length, Acc / Comp of the world points (upstream's median shift-scale normalisation and
rigid ICP, every fourth pixel per axis, no central crop: the frames are small), agreement with the full cache
(per-frame mean relative depth difference to the full-cache run, averaged over frames; 0 = identical), and the
KV-cache bytes actually held at the peak (most slots held at once, all layers, times bytes per slot). The eval
runner's dataset readers take 518-wide frames from disk; this model was trained at 112x84, hence this driver.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import jax
import numpy as np
from scipy.spatial import cKDTree

from evict3r_jax import budgets, geometry, stream, sweep
from evict3r_jax.eval import recon_metrics
from evict3r_jax.eviction import get_policy
from evict3r_jax.train import data, evaluate

POLICIES = ("evict3r", "evict3r_official", "uniform", "h2o", "random", "window")
FRACTIONS = (0.5, 0.3, 0.2, 0.1)
FULL = "none"
# Frame 0 only: the "window" policy at a budget of one frame with no recent frames, so each frame attends to frame
# 0 and itself. Against the full cache it says how much the cache is worth to the model, hence whether the policies
# can differ at all.
ANCHOR = "frame0_only"
METRICS = ("abs_rel", "delta_1.25", "ate_pct_path", "acc", "comp", "agreement", "peak_cache_bytes")


def _stream(step_fn, params, state, images):
    """Per-frame depth, world points, extrinsic and held slots per layer, stacked on a leading frame axis
    (then the budget axis, when swept)."""
    outs = {"depth": [], "world_points": [], "extrinsic": [], "held": []}
    for frame in images:
        out, state = step_fn(params, state, jax.device_put(frame))
        for key in ("depth", "world_points", "extrinsic"):
            outs[key].append(np.asarray(out[key]))
        outs["held"].append(np.asarray(out["stats"]["valid_before_eviction"]))
    return {k: np.stack(v) for k, v in outs.items()}


def acc_comp(pred_points, gt_world_points, valid, first_cam_to_world, stride: int = 4) -> dict[str, float]:
    gt = recon_metrics.points_in_first_camera(np.asarray(gt_world_points, np.float64), first_cam_to_world)
    pred, gt = recon_metrics.normalise_shift_scale(pred_points, gt, valid)
    sub = (slice(None), slice(None, None, stride), slice(None, None, stride))
    pred, gt = recon_metrics.select_valid_point_pairs(pred[sub], gt[sub], valid[sub])
    icp = recon_metrics.icp_point_to_point(pred, gt)
    pred = pred @ icp.transformation[:3, :3].T + icp.transformation[:3, 3]
    return {"acc": float(cKDTree(gt).query(pred)[0].mean()), "comp": float(cKDTree(pred).query(gt)[0].mean())}


def method_metrics(run: dict, full_depth: np.ndarray | None, seq, slot_bytes: int) -> dict[str, float]:
    m = evaluate.sequence_metrics(run["depth"], run["extrinsic"], seq.depths, seq.extrinsics)
    first = geometry.camera_to_world(seq.extrinsics[0].astype(np.float64))
    m.update(acc_comp(run["world_points"], seq.world_points, seq.valid, first))
    if full_depth is not None:
        rel = np.abs(run["depth"] - full_depth) / np.maximum(np.abs(full_depth), 1e-6)
        m["agreement"] = float(rel.reshape(len(rel), -1).mean(-1).mean())
    else:
        m["agreement"] = 0.0
    m["peak_cache_bytes"] = int(run["held"].sum(-1).max() * slot_bytes)
    return m


def run_claim(params, cfg, *, n_sequences: int = 8, n_frames: int = 64, size=(112, 84),
              policies: Sequence[str] = POLICIES, fractions: Sequence[float] = FRACTIONS, first_seed: int = 100,
              temp: float = 1.5, anchor: bool = True, log=print) -> dict:
    """Per-sequence and mean metrics per method ("none", with ``anchor`` "frame0_only", and "<policy>@<P>")."""
    hw = (size[1], size[0])
    per_method: dict[str, list] = {}
    full_step = stream.make_step(cfg, policy=FULL)
    anchor_step = stream.make_step(cfg, policy="window") if anchor else None
    n = cfg.tokens_per_frame(*hw)
    sweep_steps = {p: sweep.make_sweep_step(cfg, p) for p in policies}
    started = time.time()
    for i in range(n_sequences):
        seq = data.held_out_sequence(first_seed + i, n_frames, size, span=1.0)
        images = np.ascontiguousarray(seq.images)
        state = stream.init_state(cfg, hw, n_frames, policy=FULL, camera_capacity_frames=n_frames)
        slot_bytes = budgets.bytes_per_slot(cfg, state.kv.dtype, state.eviction.cum.dtype)
        full = _stream(full_step, params, state, images)
        per_method.setdefault(FULL, []).append(method_metrics(full, None, seq, slot_bytes))
        if anchor:
            state = stream.init_state(cfg, hw, policy="window", budget=budgets.Budget.tokens(n), window=0,
                                      horizon_frames=n_frames, camera_capacity_frames=n_frames)
            run = _stream(anchor_step, params, state, images)
            per_method.setdefault(ANCHOR, []).append(method_metrics(run, full["depth"], seq, slot_bytes))
        for policy in policies:
            states = sweep.init_sweep(cfg, hw, policy, [budgets.Budget.fraction(p, n_frames) for p in fractions],
                                      temps=[temp] * len(fractions), horizon_frames=n_frames,
                                      camera_capacity_frames=n_frames)
            slot_bytes = budgets.bytes_per_slot(cfg, sweep.unstack(states, 0).kv.dtype, get_policy(policy).cum_dtype)
            swept = _stream(sweep_steps[policy], params, states, images)
            for b, p in enumerate(fractions):
                run = {k: v[:, b] for k, v in swept.items()}
                per_method.setdefault(f"{policy}@{p:g}", []).append(method_metrics(run, full["depth"], seq,
                                                                                   slot_bytes))
        log(f"sequence {i + 1}/{n_sequences} (seed {first_seed + i}, {seq.path}) done at "
            f"{time.time() - started:.0f} s")
    means = {name: {k: float(np.nanmean([r[k] for r in rows])) for k in METRICS}
             for name, rows in per_method.items()}
    return {"sequences": n_sequences, "frames": n_frames, "size": list(size), "fractions": list(fractions),
            "policies": list(policies), "first_seed": first_seed, "mean": means, "per_sequence": per_method,
            "seconds": time.time() - started}


def markdown_table(result: dict) -> str:
    head = ("| method | P | Abs Rel | δ<1.25 | ATE % path | Acc | Comp | rel. diff. to full cache | "
            "peak KV bytes |\n|---|---|---|---|---|---|---|---|---|\n")
    rows = []
    for name, m in result["mean"].items():
        policy, _, p = name.partition("@")
        label = {FULL: "full cache", ANCHOR: "frame 0 only"}.get(policy, policy)
        share = f"{1 / result['frames']:.3f}" if policy == ANCHOR else p or "1"
        rows.append(f"| {label} | {share} | {m['abs_rel']:.3f} | "
                    f"{m['delta_1.25']:.3f} | {m['ate_pct_path']:.1f} | {m['acc']:.3f} | {m['comp']:.3f} | "
                    f"{m['agreement']:.4f} | {m['peak_cache_bytes'] / 2**20:.2f} MiB |")
    return head + "\n".join(rows) + "\n"


def plot(result: dict, path: str | Path | None = None, *, title: str | None = None):
    """Accuracy against memory: depth Abs Rel and ATE (% of the path) against the peak KV-cache MiB, one line per
    policy (its budgets P), the full cache as a star and a dotted level. Written to ``path`` when given (Agg);
    returns the figure. matplotlib is imported here only (an optional dependency: the test extra)."""
    import matplotlib

    if path is not None and "inline" not in matplotlib.get_backend():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    full = result["mean"][FULL]
    styles = ("-", "--", ":", "-.", "-", "--")
    for ax, key, label in ((axes[0], "abs_rel", "depth Abs Rel"), (axes[1], "ate_pct_path", "ATE (% of path)")):
        for i, policy in enumerate(result["policies"]):
            pts = sorted((result["mean"][f"{policy}@{p:g}"]["peak_cache_bytes"] / 2**20,
                          result["mean"][f"{policy}@{p:g}"][key], p) for p in result["fractions"])
            ax.plot([x for x, _, _ in pts], [y for _, y, _ in pts], marker="o", ls=styles[i % len(styles)],
                    label=policy)
            if i == 0:
                for x, y, p in pts:
                    ax.annotate(f"P={p:g}", (x, y), textcoords="offset points", xytext=(0, 6), fontsize=7,
                                ha="center")
        ax.axhline(full[key], color="k", ls=":", lw=1)
        ax.scatter([full["peak_cache_bytes"] / 2**20], [full[key]], marker="*", s=150, c="k", zorder=3,
                   label="full cache")
        if ANCHOR in result["mean"]:
            anchor = result["mean"][ANCHOR]
            ax.scatter([anchor["peak_cache_bytes"] / 2**20], [anchor[key]], marker="X", s=90, c="k", zorder=3,
                       label="frame 0 only")
        ax.set_xlabel("peak KV-cache MiB (all layers)")
        ax.set_ylabel(label)
        ax.set_xlim(left=0)
    axes[0].legend(fontsize=8)
    w, h = result["size"]
    fig.suptitle(title or f"{result['sequences']} held-out generated sequences x {result['frames']} frames at "
                          f"{w}x{h}: accuracy against cache memory")
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.claim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--params", default=None, help=".npz params of --preset (default: the shipped weights)")
    p.add_argument("--preset", default="small")
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--size", default="112,84")
    p.add_argument("--policies", default=",".join(POLICIES))
    p.add_argument("--fractions", default=",".join(f"{f:g}" for f in FRACTIONS))
    p.add_argument("--out", default=None, help="folder for claim.json, claim.md and claim.png")
    p.add_argument("--plot", default=None,
                   help="write the plot (accuracy against peak cache memory per policy) here too (needs matplotlib)")
    p.add_argument("--no-plot", action="store_true", help="no claim.png in --out")
    p.add_argument("--from", dest="from_json", default=None,
                   help="a claim.json of an earlier run: print its table and plot it, measuring nothing")
    args = p.parse_args(argv)
    if args.from_json is None and args.out is None:
        p.error("--out is required (unless --from re-plots an earlier run)")
    if args.from_json is not None:
        result = json.loads(Path(args.from_json).read_text())
    else:
        from evict3r_jax import config, pretrained

        if args.params is None:
            cfg, params = pretrained.load_pretrained()
        else:
            cfg = config.preset(args.preset)
            params = pretrained.load_params(args.params, cfg)
        result = run_claim(params, cfg, n_sequences=args.sequences, n_frames=args.frames,
                           size=tuple(int(v) for v in args.size.split(",")), policies=args.policies.split(","),
                           fractions=[float(f) for f in args.fractions.split(",")])
    plots = []
    if args.out is not None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        if args.from_json is None:
            (out / "claim.json").write_text(json.dumps(result, indent=1))
        (out / "claim.md").write_text(markdown_table(result))
        plots += [] if args.no_plot else [out / "claim.png"]
    plots += [] if args.plot is None else [Path(args.plot)]
    print(markdown_table(result))
    for path in plots:
        try:
            plot(result, path)
        except ImportError as err:   # the measurement is saved; the plot needs the optional matplotlib
            saved = args.from_json or Path(args.out) / "claim.json"
            print(f"no plot ({err}): pip install matplotlib, then --from {saved} --plot FILE", file=sys.stderr)
            return 1
        print(f"plot: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
