"""Cache budgets a user can state, and the static capacity that holds them.

Three ways to say how much cache a stream may use, all turned into an average per-layer token budget B:
  ``Budget.fraction(P, horizon_frames)``  the paper's semantics: P * T * N tokens per layer for a declared
                                          length T (N = tokens per frame)
  ``Budget.tokens(B)``                     B tokens per layer on average, no sequence length needed
  ``Budget.bytes(n)``                      the whole KV cache (all layers, every per-slot array) in n bytes

The static capacity per layer is C = ceil(headroom * B) + N: room for a layer whose allocation is above the
average, plus the incoming frame (eviction runs after each step, so a step needs N free slots). For a byte budget
C is derived from the bytes instead, so the allocated arrays themselves respect the bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp

from evict3r_jax.config import ModelConfig


@dataclass(frozen=True)
class Budget:
    kind: str                       # "fraction" | "tokens" | "bytes"
    value: float
    horizon_frames: int | None = None

    @staticmethod
    def fraction(p: float, horizon_frames: int) -> "Budget":
        if not 0 < p <= 1:
            raise ValueError(f"budget fraction P must be in (0, 1], got {p}")
        if horizon_frames is None or horizon_frames < 1:
            raise ValueError("a fractional budget needs the declared sequence length (horizon_frames >= 1)")
        return Budget("fraction", float(p), int(horizon_frames))

    @staticmethod
    def tokens(per_layer: float) -> "Budget":
        if not 0 < per_layer < math.inf:  # also refuses nan
            raise ValueError(f"token budget must be a positive finite number, got {per_layer}")
        return Budget("tokens", float(per_layer))

    @staticmethod
    def bytes(total: int) -> "Budget":
        if total <= 0:
            raise ValueError(f"byte budget must be positive, got {total}")
        return Budget("bytes", float(total))

    @staticmethod
    def parse(text: str, horizon_frames: int | None = None) -> "Budget":
        """'0.3' (fraction of the horizon), '2000tok' / '2000' with 'tok', '512MB' / '2GiB' / '10000000B'."""
        t = text.strip().lower().replace(" ", "")
        units = {"gib": 2**30, "mib": 2**20, "kib": 2**10, "gb": 10**9, "mb": 10**6, "kb": 10**3, "b": 1}
        if t.endswith("tok"):
            return Budget.tokens(float(t[:-3]))
        for unit, scale in units.items():
            if t.endswith(unit) and t[: -len(unit)].replace(".", "", 1).isdigit():
                return Budget.bytes(int(float(t[: -len(unit)]) * scale))
        try:
            p = float(t)
        except ValueError:
            raise ValueError(f"cannot read budget {text!r}: use e.g. 0.3, 2000tok or 512MB") from None
        return Budget.fraction(p, horizon_frames)


def bytes_per_slot(cfg: ModelConfig, dtype, cum_dtype) -> int:
    """Bytes one cache slot costs in one layer: keys, values and the per-slot metadata arrays."""
    kv = 2 * cfg.num_heads * cfg.head_dim * jnp.dtype(dtype).itemsize
    meta = 1 + 4 + 4 + jnp.dtype(cum_dtype).itemsize + 4  # valid, frame_id, token_id, cum, exposure
    return kv + meta


@dataclass(frozen=True)
class CachePlan:
    tokens_per_frame: int           # N
    budget_per_layer: float         # average B
    capacity: int                   # C slots per layer (static)


def plan_cache(cfg: ModelConfig, image_hw: tuple[int, int], budget: Budget, *, headroom: float = 1.5,
               dtype=jnp.float32, cum_dtype=jnp.float32, key_block: int = 1024) -> CachePlan:
    """Average per-layer budget and static capacity (a multiple of the attention key block when above it)."""
    if headroom < 1:
        raise ValueError(f"headroom must be >= 1, got {headroom}")
    n = cfg.tokens_per_frame(*image_hw)
    if budget.kind == "bytes":
        capacity = int(budget.value // (cfg.depth * bytes_per_slot(cfg, dtype, cum_dtype)))
        if capacity > key_block:
            capacity -= capacity % key_block
        per_layer = (capacity - n) / headroom
        if per_layer < n:
            raise ValueError(f"{int(budget.value)} bytes hold {capacity} tokens per layer: not even two frames "
                             f"of {n} tokens; raise the byte budget")
        return CachePlan(n, per_layer, capacity)
    per_layer = budget.value * budget.horizon_frames * n if budget.kind == "fraction" else budget.value
    capacity = math.ceil(headroom * per_layer) + n
    if capacity > key_block:
        capacity = math.ceil(capacity / key_block) * key_block
    return CachePlan(n, per_layer, capacity)
