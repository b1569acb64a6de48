#!/usr/bin/env python
"""Golden values of the training losses, made by running the UPSTREAM StreamVGGT loss code.

Usage:
    python tests/golden/train/make_loss_goldens.py --upstream-src /path/to/StreamVGGT/src --out tests/golden/train

This file contains no upstream code. It imports ``dust3r.losses`` from the path given (stubbing the modules that
file imports but the losses used here never call: gsplat, lpips, accelerate, dust3r.inference,
dust3r.utils.camera), draws seeded inputs, evaluates upstream's ``DistillLoss.compute_loss`` (no track term) and
its ``CameraLoss`` / ``DepthOrPmapLoss`` parts in training mode, differentiates the total with torch autograd,
and saves inputs, values and gradients to losses.npz (float64 inputs rounded to float32).
"""

import argparse
import os
import sys
import types

import numpy as np

STUBBED = ("gsplat", "lpips", "accelerate", "dust3r.inference", "dust3r.utils.camera")


def import_upstream_losses(src):
    for name in STUBBED:
        module = types.ModuleType(name)
        for attr in ("rasterization", "get_pred_pts3d", "find_opt_scaling", "pose_encoding_to_camera",
                     "camera_to_pose_encoding", "relative_pose_absT_quatR", "Accelerator"):
            setattr(module, attr, None)
        sys.modules[name] = module
    sys.path.insert(0, os.path.abspath(src))
    import dust3r.losses as losses  # noqa: E402

    return losses


def make_inputs(seed=0, b=2, s=3, h=12, w=16):
    rng = np.random.default_rng(seed)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    gt_points = f32(rng.normal(0, 1, (b, s, h, w, 3)) + np.array([0, 0, 3.0]))
    valid = rng.random((b, s, h, w)) > 0.15
    valid[:, 2] = False  # a frame with no valid pixel in the batch: upstream falls back to all pixels
    return dict(
        pred_pose=f32(rng.normal(0, 0.3, (b, s, 9))),
        gt_pose=f32(rng.normal(0, 0.3, (b, s, 9))),
        pred_depth=f32(rng.uniform(0.5, 4.0, (b, s, h, w))),
        gt_depth=f32(rng.uniform(0.5, 4.0, (b, s, h, w))),
        depth_conf=f32(1 + rng.exponential(1.0, (b, s, h, w))),
        pred_points=f32(gt_points + rng.normal(0, 0.3, gt_points.shape)),
        gt_points=gt_points,
        points_conf=f32(1 + rng.exponential(1.0, (b, s, h, w))),
        valid=valid,
    )


def run(losses, x):
    import torch

    t = {k: torch.tensor(v, dtype=torch.float64 if v.dtype != bool else torch.bool) for k, v in x.items()}
    for k in ("pred_pose", "pred_depth", "pred_points", "depth_conf", "points_conf"):
        t[k].requires_grad_(True)
    s = x["valid"].shape[1]
    preds = [dict(camera_pose=t["pred_pose"][:, i], depth=t["pred_depth"][:, i, ..., None],
                  depth_conf=t["depth_conf"][:, i], pts3d_in_other_view=t["pred_points"][:, i],
                  conf=t["points_conf"][:, i]) for i in range(s)]
    gts = [dict(camera_pose=t["gt_pose"][:, i], depth=t["gt_depth"][:, i, ..., None],
                depth_conf=torch.ones_like(t["depth_conf"][:, i]), pts3d_in_other_view=t["gt_points"][:, i],
                conf=torch.ones_like(t["points_conf"][:, i]), valid_mask=t["valid"][:, i]) for i in range(s)]
    criterion = losses.DistillLoss()
    criterion.train()
    total, details = criterion.compute_loss(gts, preds)
    total.backward()
    out = {"total": total.item(), "camera": details["Lcamera"], "depth": details["Ldepth"],
           "points": details["Lpmap"]}
    out["camera_only"] = losses.CameraLoss(delta=0.1, weights=(1.0, 1.0, 0.5))(
        t["pred_pose"].detach(), t["gt_pose"]).item()
    dense = losses.DepthOrPmapLoss(alpha=0.1)
    dense.train()
    out["points_frame0"] = dense(t["pred_points"][:, 0].detach(), t["gt_points"][:, 0], t["points_conf"][:, 0].detach(),
                                 torch.ones_like(t["points_conf"][:, 0]), t["valid"][:, 0]).item()
    out["depth_frame0"] = dense(t["pred_depth"][:, 0, ..., None].detach(), t["gt_depth"][:, 0, ..., None],
                                t["depth_conf"][:, 0].detach(), torch.ones_like(t["depth_conf"][:, 0]), t["valid"][:, 0]).item()
    grads = {f"grad_{k}": t[k].grad.numpy() for k in ("pred_pose", "pred_depth", "pred_points", "depth_conf",
                                                      "points_conf")}
    return out, grads


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--upstream-src", required=True)
    parser.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    args = parser.parse_args()
    losses = import_upstream_losses(args.upstream_src)
    x = make_inputs()
    values, grads = run(losses, x)
    np.savez_compressed(os.path.join(args.out, "losses.npz"), **x, **grads,
                        **{f"value_{k}": np.float64(v) for k, v in values.items()})
    print({k: round(v, 6) for k, v in values.items()})


if __name__ == "__main__":
    main()
