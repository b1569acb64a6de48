"""Golden vectors for the official Evict3R (EV) eviction procedure, on a tiny random-init StreamVGGT.

Usage (see README.md in this folder for how the source trees are prepared):

    python make_ev_goldens.py --upstream-src SCRATCH/src --out tests/golden/evict3r \
        [--sv-src SCRATCH_SV/src]

--upstream-src is the `src/` folder of a StreamVGGT checkout with the five Evict3R files applied;
--sv-src (optional) is the `src/` folder of an unmodified StreamVGGT checkout, used only to check that EV with
eviction=False reproduces plain SV `inference()`.

This script contains no upstream or Evict3R code. It imports the package from the given path, builds a tiny model,
re-initialises it from a seed, and runs `StreamVGGT.inference` unchanged. To log what the code does it only
*observes*: it wraps three EV methods by name (calling the originals and returning their results untouched), adds a
forward pre-hook and a forward hook on the aggregator, and reads (never writes) the local variables of the running
`inference` frame. Every number saved is produced by the EV code, except the quantities marked "recomputed" in the
README (variance, alpha, budget and ranking score, recomputed from the code's own inputs with the same torch ops,
and checked against what the code returned).
"""

import argparse
import contextlib
import hashlib
import io
import json
import os
import sys
import types
from collections import OrderedDict

import numpy as np
import torch
import torch.nn.functional as F

SEED_PARAMS = 0
SEED_IMAGES = 1
T, H, W = 14, 42, 56
EV_FILES = {
    # path under src/streamvggt : commit of soroush-mim/evict3r it was taken from
    "layers/attention.py": "c1e15ab9fec9bdeab66ee7c374fe81ad62748b40",
    "layers/block.py": "c1e15ab9fec9bdeab66ee7c374fe81ad62748b40",
    "models/aggregator.py": "c1e15ab9fec9bdeab66ee7c374fe81ad62748b40",
    "models/streamvggt.py": "164fac4a14180fabc2e77bd06fb5e0aa51128556",
    "heads/camera_head.py": "c1e15ab9fec9bdeab66ee7c374fe81ad62748b40",
}
SV_COMMIT = "3e28c5c5d31128cc45a2f4832245664cb899d764"

AGG_KW = dict(img_size=518, patch_size=14, embed_dim=32, depth=4, num_heads=2, mlp_ratio=4.0,
              num_register_tokens=4, patch_embed="conv", rope_freq=100)
CAM_KW = dict(dim_in=64, trunk_depth=2, num_heads=2, mlp_ratio=4)
DPT_COMMON = dict(dim_in=64, patch_size=14, conf_activation="expp1", features=16,
                  out_channels=[8, 16, 32, 32], intermediate_layer_idx=[0, 1, 2, 3])
DEPTH_KW = dict(DPT_COMMON, output_dim=2, activation="exp")
POINT_KW = dict(DPT_COMMON, output_dim=4, activation="inv_log")

# (P, temp) runs with eviction=True; plus the eviction=False run "noevict".
# (0.3, 1e-4): sharp alpha, layers emptied (spec D.6). (0.8, 0.006): an extra run, not in the brief's grid, where
# alpha is clearly non-uniform (the tiny model's variances are ~1e-3, so temp 0.5 and 1.5 give near-uniform alpha)
# but no layer empties, no protected token is evicted and no ranking tie sits on the eviction boundary.
RUNS = [(p, t) for p in (0.1, 0.3, 0.5, 0.8) for t in (0.5, 1.5)] + [(0.3, 1e-4), (0.8, 0.006)]
HEAVY = ("depth", "depth_conf", "world_points", "world_points_conf", "aggregator_tokens")


def run_name(p, t):
    return "noevict" if p is None else f"{p:g}_{t:g}"


# --------------------------------------------------------------------------------------------- import + build
def install_stubs():
    """transformers / huggingface_hub are only needed for a base class and a mixin (spec A.5)."""
    if "transformers.file_utils" not in sys.modules:
        tr = types.ModuleType("transformers")
        fu = types.ModuleType("transformers.file_utils")

        class ModelOutput(OrderedDict):
            pass

        fu.ModelOutput = ModelOutput
        tr.file_utils = fu
        sys.modules["transformers"] = tr
        sys.modules["transformers.file_utils"] = fu
    if "huggingface_hub" not in sys.modules:
        hh = types.ModuleType("huggingface_hub")

        class PyTorchModelHubMixin:
            pass

        hh.PyTorchModelHubMixin = PyTorchModelHubMixin
        sys.modules["huggingface_hub"] = hh


def import_streamvggt(src):
    for name in [m for m in sys.modules if m == "streamvggt" or m.startswith("streamvggt.")]:
        del sys.modules[name]
    sys.path.insert(0, os.path.abspath(src))
    try:
        from streamvggt.models.streamvggt import StreamVGGT
        from streamvggt.models.aggregator import Aggregator
        from streamvggt.heads.camera_head import CameraHead
        from streamvggt.heads.dpt_head import DPTHead
        from streamvggt.layers.layer_scale import LayerScale
    finally:
        sys.path.pop(0)
    return StreamVGGT, Aggregator, CameraHead, DPTHead, LayerScale


def build_tiny(mods):
    StreamVGGT, Aggregator, CameraHead, DPTHead, _ = mods
    model = StreamVGGT.__new__(StreamVGGT)
    torch.nn.Module.__init__(model)
    model.aggregator = Aggregator(**AGG_KW)
    model.camera_head = CameraHead(**CAM_KW)
    model.depth_head = DPTHead(**DEPTH_KW)
    model.point_head = DPTHead(**POINT_KW)
    model.track_head = None
    return model.eval()


def reinit(model, LayerScale, seed):
    """Seeded re-initialisation of every parameter; fails on any parameter it has no rule for."""
    g = torch.Generator().manual_seed(seed)
    owner = {}
    for mname, mod in model.named_modules():
        for pname, _ in mod.named_parameters(recurse=False):
            owner[f"{mname}.{pname}" if mname else pname] = (mod, pname)
    with torch.no_grad():
        for name, p in model.named_parameters():
            mod, pname = owner[name]
            if isinstance(mod, (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d)) and pname == "weight":
                fan_in = torch.nn.init._calculate_fan_in_and_fan_out(p)[0]
                p.copy_(torch.randn(p.shape, generator=g) / fan_in ** 0.5)
            elif isinstance(mod, (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d,
                                  torch.nn.LayerNorm)) and pname == "bias":
                p.copy_(0.01 * torch.randn(p.shape, generator=g))
            elif isinstance(mod, torch.nn.LayerNorm) and pname == "weight":
                p.copy_(1.0 + 0.01 * torch.randn(p.shape, generator=g))
            elif isinstance(mod, LayerScale) and pname == "gamma":
                p.copy_(0.3 + 0.7 * torch.rand(p.shape, generator=g))
            elif name in ("aggregator.camera_token", "aggregator.register_token", "camera_head.empty_pose_tokens"):
                p.copy_(torch.randn(p.shape, generator=g))
            else:
                raise RuntimeError(f"no init rule for parameter {name} ({type(mod).__name__})")


def make_images(seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (T, 3, H, W), generator=g).to(torch.float32) / 255.0


# --------------------------------------------------------------------------------------------- observation
def _inference_locals():
    f = sys._getframe(1)
    while f is not None and f.f_code.co_name != "inference":
        f = f.f_back
    assert f is not None, "not called from StreamVGGT.inference"
    return f.f_locals


class Recorder:
    """Observes one EV `inference` call; tracks global token ids (frame * N + index in frame) per layer."""

    def __init__(self, model, P, temp):
        self.model, self.P, self.temp = model, P, temp
        self.L = model.aggregator.depth
        self.N = 1 + AGG_KW["num_register_tokens"] + (H // 14) * (W // 14)
        L, TN = self.L, T * self.N
        nanf = lambda: np.full((T, L, TN), np.nan, np.float32)
        self.A = nanf()                    # A_l of frame i, by token id
        self.cum = nanf()                  # cum after frame i's update, before eviction (float16 values)
        self.exp = np.full((T, L, TN), -1, np.int64)
        self.score = nanf()                # recomputed ranking score at frames where get_remove_indices ran
        self.retained = np.zeros((T, L, TN), bool)
        self.n_keys = np.zeros((T, L), np.int64)          # K_l = len(A_l) at frame i
        self.tk_rm = np.full((T, L), np.iinfo(np.int32).min, np.int64)
        self.rm_num = np.zeros((T, L), np.int64)          # tokens removed at frame i
        self.var = np.full((T, L), np.nan, np.float32)
        self.alpha = np.full((T, L), np.nan, np.float32)
        self.budget = np.full((T, L), np.nan, np.float32)
        self.boundary_tie = np.zeros((T, L), bool)
        self.boundary_tie_finite = np.zeros((T, L), bool)
        self.n_inf_removed = np.zeros((T, L), np.int64)
        self.compact_called = np.zeros(T, bool)
        self.tokens = []                   # aggregator outputs per frame, [L, N, 2C]
        self.ids = [np.zeros(0, np.int64) for _ in range(L)]
        self.k_by_id = [dict() for _ in range(L)]
        self.frame = -1
        self._cum_pre_done = np.zeros(T, bool)

    def _store_state(self, i, cum_list, exp_list):
        for l in range(self.L):
            ids = self.ids[l]
            c = cum_list[l].detach().numpy()
            e = exp_list[l].detach().numpy()
            assert c.dtype == np.float16 and e.dtype == np.int64 and len(c) == len(ids) == len(e)
            self.cum[i, l, ids] = c.astype(np.float32)
            self.exp[i, l, ids] = e

    def _check_cache(self, pkv):
        for l in range(self.L):
            k, v, pos = pkv[l]
            ids = self.ids[l]
            assert k.shape[2] == len(ids) and pos.shape[1] == len(ids)
            assert np.all(np.diff(ids) > 0), "cache order is not ascending id order"
            for j, tid in enumerate(ids):
                kk = self.k_by_id[l].get(int(tid))
                if kk is None:
                    self.k_by_id[l][int(tid)] = k[0, :, j].clone()
                else:
                    assert torch.equal(kk, k[0, :, j]), "id tracking broken"

    # aggregator pre-hook: state at the end of frame i-1 (after its update and eviction)
    def pre_hook(self, mod, args, kwargs):
        i = kwargs["past_frame_idx"]
        self.frame = i
        if i == 0:
            return
        loc = _inference_locals()
        pkv = kwargs["past_key_values"]
        self._check_cache(pkv)
        for l in range(self.L):
            self.retained[i - 1, l, self.ids[l]] = True
        if self.P is not None:
            cum, exp = loc["cum_attn_maps"], loc["exposure_counts_layers"]
            if self._cum_pre_done[i - 1]:
                for l in range(self.L):   # post-eviction state is the pre-eviction state restricted to kept ids
                    ids = self.ids[l]
                    assert np.array_equal(self.cum[i - 1, l, ids], cum[l].numpy().astype(np.float32))
                    assert np.array_equal(self.exp[i - 1, l, ids], exp[l].numpy())
            else:
                self._store_state(i - 1, cum, exp)
                self._cum_pre_done[i - 1] = True

    def fwd_hook(self, mod, args, kwargs, out):
        i = self.frame
        tokens, _, pkv, maps = out
        assert len(maps) == self.L
        self.tokens.append(torch.stack([t[0, 0] for t in tokens]).detach().numpy())
        N = self.N
        for l in range(self.L):
            self.ids[l] = np.concatenate([self.ids[l], i * N + np.arange(N)])
            a = maps[l].detach()
            assert a.dtype == torch.float32 and a.dim() == 1 and len(a) == len(self.ids[l])
            self.A[i, l, self.ids[l]] = a.numpy()
            self.n_keys[i, l] = len(a)
        self._check_cache(pkv)

    def wrap(self):
        m = self.model
        orig_cla, orig_gri, orig_cmp = m.compute_layer_alphas, m.get_remove_indices, m.compact_kv_cache_per_layer

        def compute_layer_alphas(attn_maps, frame_token_num, len_frames, S, L, P=0.8, epsilon=1e-6, temp=1.0):
            out = orig_cla(attn_maps, frame_token_num, len_frames, S, L, P=P, epsilon=epsilon, temp=temp)
            assert S == self.frame and frame_token_num == self.N and len_frames == T and L == self.L
            # recomputed with the code's own inputs (see README), and checked against its result
            var = torch.stack([a.var(unbiased=False) for a in attn_maps])
            alpha = F.softmax(-var / temp, dim=0)
            budget = len_frames * L * frame_token_num * P * alpha
            assert ((frame_token_num * (S + 1)) - budget).int().tolist() == out
            self.var[S], self.alpha[S], self.budget[S] = var.numpy(), alpha.numpy(), budget.numpy()
            self.tk_rm[S] = out
            return out

        def get_remove_indices(cum_maps, token_per_frame_num, S, tk_rm, exp_layers, *a, **kw):
            out = orig_gri(cum_maps, token_per_frame_num, S, tk_rm, exp_layers, *a, **kw)
            assert S == self.frame
            self._store_state(S, cum_maps, exp_layers)
            self._cum_pre_done[S] = True
            for l in range(self.L):
                ids = self.ids[l]
                sc = cum_maps[l] / (exp_layers[l] + 1e-6)
                self.score[S, l, ids] = sc.numpy()
                if out[l] is None:
                    continue
                r = out[l].numel()
                self.rm_num[S, l] = r
                s = torch.sort(sc).values
                self.boundary_tie[S, l] = bool(0 < r < len(s) and s[r - 1] == s[r])
                self.boundary_tie_finite[S, l] = bool(self.boundary_tie[S, l] and torch.isfinite(s[r - 1]))
                self.n_inf_removed[S, l] = int(torch.isinf(sc[out[l]]).sum())
            return out

        def compact_kv_cache_per_layer(kv, rem, cum, exp, **kw):
            out = orig_cmp(kv, rem, cum, exp, **kw)
            S = self.frame
            self.compact_called[S] = True
            keep = out[1]
            for l in range(self.L):
                kl = keep[l].numpy()
                assert np.all(np.diff(kl) > 0)
                self.ids[l] = self.ids[l][kl]
            return out

        m.compute_layer_alphas = compute_layer_alphas
        m.get_remove_indices = get_remove_indices
        m.compact_kv_cache_per_layer = compact_kv_cache_per_layer
        return [m.aggregator.register_forward_pre_hook(self.pre_hook, with_kwargs=True),
                m.aggregator.register_forward_hook(self.fwd_hook, with_kwargs=True)]

    def unwrap(self, handles):
        for h in handles:
            h.remove()
        for n in ("compute_layer_alphas", "get_remove_indices", "compact_kv_cache_per_layer"):
            del self.model.__dict__[n]

    def finish(self):
        for l in range(self.L):    # last frame: the cache after appending frame T-1 (no eviction there)
            self.retained[T - 1, l, self.ids[l]] = True


def outputs_of(ress):
    g = lambda k: torch.cat([r[k] for r in ress], 0).detach().numpy()
    return dict(depth=g("depth"), depth_conf=g("depth_conf"), world_points=g("pts3d_in_other_view"),
                world_points_conf=g("conf"), camera_pose=g("camera_pose"))


def run_ev(model, frames, P, temp):
    rec = Recorder(model, P, temp)
    handles = rec.wrap()
    log = io.StringIO()
    try:
        with torch.no_grad(), contextlib.redirect_stdout(log):
            if P is None:
                out = model.inference(frames, eviction=False)
            else:
                out = model.inference(frames, eviction=True, P=P, temp=temp)
    finally:
        rec.unwrap(handles)
    rec.finish()
    arrays = outputs_of(out.ress)
    arrays.update(retained=rec.retained, A=rec.A, n_keys=rec.n_keys, aggregator_tokens=np.stack(rec.tokens))
    if P is not None:
        arrays.update(cum=rec.cum, exposure=rec.exp, score=rec.score, tk_rm=rec.tk_rm, rm_num=rec.rm_num,
                      var=rec.var, alpha=rec.alpha, budget=rec.budget, boundary_tie=rec.boundary_tie,
                      boundary_tie_finite=rec.boundary_tie_finite,
                      n_inf_removed=rec.n_inf_removed, compact_called=rec.compact_called)
    return arrays, log.getvalue()


def summarize(a, N, L):
    s = {}
    ev = np.nonzero(a["rm_num"].sum(1) > 0)[0]
    s["eviction_frames"] = ev.tolist()
    s["compact_called_frames"] = np.nonzero(a["compact_called"])[0].tolist()
    s["tk_rm_positive_frames"] = np.nonzero((a["tk_rm"] > 0).any(1))[0].tolist()
    s["cache_len_after_frame"] = a["retained"].sum(-1).tolist()
    s["removed_per_frame_layer"] = a["rm_num"].tolist()
    s["protected_inf_removed_per_frame_layer"] = a["n_inf_removed"].tolist()
    s["layers_emptied"] = [[int(i), int(l)] for i, l in zip(*np.nonzero(a["retained"].sum(-1)[:-1] == 0))]
    s["boundary_ties"] = [[int(i), int(l)] for i, l in zip(*np.nonzero(a["boundary_tie"]))]
    s["first_boundary_tie_frame"] = s["boundary_ties"][0][0] if s["boundary_ties"] else None
    s["boundary_ties_finite"] = [[int(i), int(l)] for i, l in zip(*np.nonzero(a["boundary_tie_finite"]))]
    ids = np.arange(a["cum"].shape[-1])
    protected = (ids < N) | ((ids % N) < 5)
    fin = ~np.isnan(a["cum"])
    over = np.isinf(a["cum"]) & fin & ~protected[None, None]
    s["fp16_overflow_inf_unprotected"] = int(over.sum())
    s["max_finite_cum"] = float(np.nanmax(np.where(np.isinf(a["cum"]), np.nan, a["cum"])))
    s["frame0_tokens_retained_after_last_eviction"] = a["retained"][T - 2, :, :N].sum(-1).tolist()
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream-src", required=True, help="src/ of StreamVGGT with the five Evict3R files applied")
    ap.add_argument("--sv-src", default=None, help="src/ of unmodified StreamVGGT (optional parity check)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    torch.set_num_threads(1)
    install_stubs()
    sha = {f: hashlib.sha256(open(os.path.join(args.upstream_src, "streamvggt", f), "rb").read()).hexdigest()
           for f in EV_FILES}
    mods = import_streamvggt(args.upstream_src)
    model = build_tiny(mods)
    reinit(model, mods[4], SEED_PARAMS)
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    N = 1 + AGG_KW["num_register_tokens"] + (H // 14) * (W // 14)
    images = make_images(SEED_IMAGES)
    frames = [{"img": images[i:i + 1]} for i in range(T)]

    arrays = {f"sd/{k}": v.numpy() for k, v in sd.items()}
    arrays["images"] = images.numpy()
    meta_runs = {}
    for P, temp in [(None, None)] + RUNS:
        name = run_name(P, temp)
        a, log = run_ev(model, frames, P, temp)
        b, _ = run_ev(model, frames, P, temp)
        for k in a:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True), f"{name}/{k} not deterministic"
        for k in ("depth", "depth_conf", "world_points", "world_points_conf", "camera_pose"):
            assert np.isfinite(a[k]).all(), f"{name}/{k} not finite"
        meta_runs[name] = dict(eviction=P is not None, P=P, temp=temp, deterministic_two_runs=True)
        if P is not None:
            meta_runs[name]["summary"] = summarize(a, N, model.aggregator.depth)
            meta_runs[name]["printed_num_tokens_to_evict"] = [int(x.split(":")[1]) for x in log.splitlines()
                                                             if x.startswith("num tokens to evict")]
        if P is not None:
            # per-pixel outputs and aggregator tokens only at a few frames, to keep the folder small (README)
            s = meta_runs[name]["summary"]
            out_frames = {s["eviction_frames"][0] + 1, T - 1} if s["eviction_frames"] else {T - 1}
            if s["first_boundary_tie_frame"] is not None:
                out_frames.add(s["first_boundary_tie_frame"])
            out_frames = np.array(sorted(out_frames), np.int64)
            a["out_frames"] = out_frames
            for k in HEAVY:
                a[k] = a[k][out_frames]
            s["out_frames"] = out_frames.tolist()
        for k, v in a.items():
            arrays[f"run/{name}/{k}"] = v
        print(name, meta_runs[name].get("summary", {}).get("eviction_frames"), flush=True)

    sv_parity = None
    if args.sv_src:
        sv = import_streamvggt(args.sv_src)
        svm = build_tiny(sv)
        svm.load_state_dict(sd)
        with torch.no_grad():
            so = outputs_of(svm.inference(frames).ress)
        sv_parity = {k: dict(max_abs=float(np.abs(so[k] - arrays[f"run/noevict/{k}"]).max()),
                             max_abs_ref=float(np.abs(so[k]).max())) for k in so}
        print("SV parity (max abs diff, EV eviction=False vs SV inference):", sv_parity)

    os.makedirs(args.out, exist_ok=True)
    np.savez_compressed(os.path.join(args.out, "ev_tiny.npz"), **arrays)
    meta = dict(
        T=T, H=H, W=W, B=1, N=N, dtype="float32", device="cpu", torch_num_threads=1,
        aggregator_kwargs=AGG_KW, camera_head_kwargs=CAM_KW, depth_head_kwargs=DEPTH_KW, point_head_kwargs=POINT_KW,
        track_head=None, seeds=dict(params=SEED_PARAMS, images=SEED_IMAGES),
        init=dict(linear_conv_weight="N(0, 1/fan_in) (torch fan_in convention)", bias="N(0, 0.01^2)",
                  layernorm_weight="1 + N(0, 0.01^2)", layerscale_gamma="U(0.3, 1.0)",
                  camera_register_tokens="N(0,1)", empty_pose_tokens="N(0,1)",
                  order="model.named_parameters() order, one torch.Generator"),
        images="torch.randint(0,256,(T,3,H,W), Generator(seed)) / 255, float32",
        ev_repo="soroush-mim/evict3r", ev_files=EV_FILES, ev_files_sha256=sha,
        sv_repo="wzzheng/StreamVGGT", sv_commit=SV_COMMIT,
        torch_version=torch.__version__, numpy_version=np.__version__, python=sys.version.split()[0],
        runs=meta_runs, sv_parity_eviction_false_vs_sv_inference=sv_parity,
    )
    with open(os.path.join(args.out, "ev_tiny.json"), "w") as f:
        json.dump(meta, f, indent=1)


if __name__ == "__main__":
    main()
