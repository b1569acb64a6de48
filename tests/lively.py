"""Random parameters in which every block matters (upstream init leaves LayerScale at 0.01, tokens at 1e-6)."""

import jax
import numpy as np

from evict3r_jax import model


def lively_params(cfg, seed=0):
    params = model.init_params(cfg, seed=seed)
    rng = np.random.default_rng(seed)

    def liven(path, x):
        name = "/".join(str(getattr(k, "key", k)) for k in path)
        if name.endswith("gamma"):
            return rng.uniform(0.3, 1.0, x.shape).astype(np.float32)
        if name.endswith("_token") or name.endswith("register_tokens") or name.endswith("empty_pose_tokens"):
            return rng.normal(0, 1, x.shape).astype(np.float32)
        if name.endswith("bias"):
            return rng.normal(0, 0.05, x.shape).astype(np.float32)
        return np.asarray(x)

    return jax.tree_util.tree_map_with_path(liven, params)
