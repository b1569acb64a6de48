"""A plain dynamic-shape reference of the official Evict3R procedure, written from the spec (section D).

Caches are per-layer Python lists compacted by index selection, exactly as the official code keeps them; the
network is run eagerly, one layer at a time, reusing the model's block functions, with the attention
probabilities materialised. Nothing here is jitted or static-shape: it is what ``evict3r_official`` in
``evict3r_jax.eviction`` must reproduce with fixed-size arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import aggregator, layers


def official_budgets(A, n, T, i, L, temp, P):
    """compute_layer_alphas: tk_rm_l = int32(N (i+1) - T L N P softmax(-var/temp)_l), float32 throughout."""
    var = np.array([np.mean(np.square(a - a.mean(dtype=np.float32)), dtype=np.float32) for a in A], np.float32)
    z = -var / np.float32(temp)
    alpha = np.exp(z - z.max()) / np.exp(z - z.max()).sum(dtype=np.float32)
    return (np.float32(n * (i + 1)) - np.float32(T * L * n * P) * alpha.astype(np.float32)).astype(np.int32)


class OfficialReference:
    def __init__(self, params, cfg, T, P, temp):
        self.p, self.cfg, self.T, self.P, self.temp = params["aggregator"], cfg, T, P, temp
        L = cfg.depth
        self.k = [None] * L      # [H, K_l, Dh] keys after k_norm and RoPE
        self.v = [None] * L
        self.ids = [np.zeros(0, np.int64) for _ in range(L)]
        self.cum = [None] * L    # float16
        self.exp = [None] * L    # int64

    def layer_params(self, group, layer):
        return jax.tree_util.tree_map(lambda x: x[layer], self.p[group])

    def step(self, i, frame):
        """Runs frame i; returns the aggregator outputs [L, N, 2C] and applies the procedure's eviction."""
        cfg = self.cfg
        h, w, _ = frame.shape
        x = aggregator.embed_frames(self.p, cfg, jnp.asarray(frame)[None], jnp.asarray([i == 0]))
        n = x.shape[1]
        pos = aggregator.token_positions(cfg, h, w)
        outs, A = [], []
        for l in range(cfg.depth):
            x, _ = layers.block(self.layer_params("frame_blocks", l), x, num_heads=cfg.num_heads, eps=1e-5,
                                core=layers.plain_core(), pos=pos, rope_base=cfg.rope_freq)
            frame_out = x
            stat = {}

            def core(q, k, v, l=l, stat=stat):
                keys = k[0] if self.k[l] is None else jnp.concatenate([self.k[l], k[0]], axis=1)
                vals = v[0] if self.v[l] is None else jnp.concatenate([self.v[l], v[0]], axis=1)
                self.k[l], self.v[l] = keys, vals
                weights = layers.attention_weights(q[0], keys, None)          # [H, N, K]
                stat["A"] = np.asarray(weights.mean(0).sum(0), np.float32)   # mean over heads, sum over queries
                return jnp.einsum("hmc,hcd->hmd", weights, vals)[None], None

            x, _ = layers.block(self.layer_params("global_blocks", l), frame_out, num_heads=cfg.num_heads,
                                eps=1e-5, core=core, pos=pos, rope_base=cfg.rope_freq)
            self.ids[l] = np.concatenate([self.ids[l], i * n + np.arange(n)])
            outs.append(np.concatenate([np.asarray(frame_out[0]), np.asarray(x[0])], -1))
            A.append(stat["A"])
        self.evict(i, A, n)
        return np.stack(outs)

    def evict(self, i, A, n):
        L, S = self.cfg.depth, self.cfg.num_special_tokens
        if i == 0:
            self.cum = [np.full(len(a), np.inf, np.float16) for a in A]
            self.exp = [np.ones(len(a), np.int64) for a in A]
            return
        if i >= self.T - 1:
            return
        tk_rm = official_budgets(A, n, self.T, i, L, self.temp, self.P)
        for l, a in enumerate(A):
            K, old = len(a), len(self.cum[l])
            new = (a * np.float32(K)).astype(np.float16)
            new[:old] = (new[:old] + self.cum[l]).astype(np.float16)
            exp = np.ones(K, np.int64)
            exp[:old] = self.exp[l] + 1
            new[K - n:K - n + S] = np.inf
            self.cum[l], self.exp[l] = new, exp
        if not (tk_rm > 0).any():
            return
        for l in range(L):
            K = len(self.cum[l])
            rm = int(tk_rm[l]) - (n * (i + 1) - K)
            if rm <= 0:
                continue
            score = self.cum[l].astype(np.float32) / (self.exp[l].astype(np.float32) + np.float32(1e-6))
            removed = np.argsort(score, kind="stable")[:rm]  # lowest scores; ties: earliest position first
            keep = np.setdiff1d(np.arange(K), removed)       # ascending: the code preserves the order
            self.k[l], self.v[l] = self.k[l][:, keep], self.v[l][:, keep]
            self.ids[l], self.cum[l], self.exp[l] = self.ids[l][keep], self.cum[l][keep], self.exp[l][keep]
