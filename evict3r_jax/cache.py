"""Static-shape KV caches for streaming: the global-attention cache and the camera-trunk cache.

Every array has a fixed capacity chosen at set-up, so one compiled step serves a whole stream. Slots are
marked by ``valid``; a new frame's tokens are scattered into free slots, and attention runs over all slots
with the validity mask. Keys are stored *after* k_norm and RoPE: both are per-token, so this equals upstream's
re-normalising and re-rotating every cached key at every step.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from evict3r_jax.trees import pytree_dataclass

from evict3r_jax import hardware, layers
from evict3r_jax.config import ModelConfig
from evict3r_jax.eviction import EvictionState

CAMERA_MODES = ("upstream", "per_iteration")



# A bf16 cache is stored as the uint16 bits of its values. XLA's CPU backend has no bf16 scatter or slice: it
# converted the whole [L, H, C, Dh] buffer to f32 and back around every layer's write (four passes over the
# cache per layer), and bitcasting a bf16 buffer inside the layer loop was a full copy as well. Integer slots
# are written in place; the bits become bf16 again only per layer slice, where attention reads them (the CPU
# kernel takes the bits as they are).
BITS_OF = {jnp.dtype(jnp.bfloat16): jnp.dtype(jnp.uint16)}
VALUE_OF = {bits: value for value, bits in BITS_OF.items()}


def storage_dtype(dtype) -> jnp.dtype:
    """The dtype the cache keeps keys and values in, for values of ``dtype``."""
    return BITS_OF.get(jnp.dtype(dtype), jnp.dtype(dtype))


def value_dtype(stored_dtype) -> jnp.dtype:
    """The dtype of the values a cache buffer of ``stored_dtype`` holds."""
    return VALUE_OF.get(jnp.dtype(stored_dtype), jnp.dtype(stored_dtype))


def to_storage(values: Array, stored_dtype) -> Array:
    stored_dtype = jnp.dtype(stored_dtype)
    values = values.astype(value_dtype(stored_dtype))
    return jax.lax.bitcast_convert_type(values, stored_dtype) if stored_dtype in VALUE_OF else values


def from_storage(stored: Array) -> Array:
    return jax.lax.bitcast_convert_type(stored, VALUE_OF[stored.dtype]) if stored.dtype in VALUE_OF else stored


@pytree_dataclass
class KVCache:
    """Global-attention cache of every aggregator layer (L = depth, C = capacity in tokens)."""

    k: Float[Array, "L H C Dh"]   # keys after k_norm and RoPE (bf16 ones as uint16 bits: ``storage_dtype``)
    v: Float[Array, "L H C Dh"]
    valid: Bool[Array, "L C"]
    frame_id: Int[Array, "L C"]   # stream index of the frame a slot holds, -1 when empty
    token_id: Int[Array, "L C"]   # index of the token within its frame (0 = camera token)

    @property
    def dtype(self) -> jnp.dtype:
        """The dtype of the cached keys and values (bf16 for a cache stored as uint16 bits)."""
        return value_dtype(self.k.dtype)


@pytree_dataclass
class CameraCache:
    """Camera-trunk cache: one token per refinement iteration per frame, per trunk block (D blocks)."""

    k: Float[Array, "D H Cc Dh"]
    v: Float[Array, "D H Cc Dh"]
    valid: Bool[Array, "Cc"]
    frame_id: Int[Array, "Cc"]
    iteration: Int[Array, "Cc"]


@pytree_dataclass
class StreamState:
    kv: KVCache
    camera: CameraCache
    eviction: EvictionState
    step: Int[Array, ""]          # index of the next frame


def init_caches(cfg: ModelConfig, image_hw: tuple[int, int], capacity: int, camera_capacity_frames: int,
                dtype=jnp.float32) -> tuple[KVCache, CameraCache]:
    """Empty caches: ``capacity`` token slots per global layer, ``camera_capacity_frames`` frames of camera tokens.

    Past its capacity the camera cache drops the oldest frame other than frame 0 (reported by the step).
    """
    n = cfg.tokens_per_frame(*image_hw)
    if capacity < n:
        raise ValueError(f"cache capacity {capacity} tokens per layer cannot hold one frame of {n} tokens")
    if camera_capacity_frames < 2:
        raise ValueError(f"camera_capacity_frames must be >= 2 (frame 0 plus the current), "
                         f"got {camera_capacity_frames}")
    L, H, Dh, C = cfg.depth, cfg.num_heads, cfg.head_dim, capacity
    stored = storage_dtype(dtype)
    kv = KVCache(k=jnp.zeros((L, H, C, Dh), stored), v=jnp.zeros((L, H, C, Dh), stored),
                 valid=jnp.zeros((L, C), bool), frame_id=jnp.full((L, C), -1, jnp.int32),
                 token_id=jnp.full((L, C), -1, jnp.int32))
    Cc = camera_capacity_frames * cfg.camera_iterations
    D, Hc = cfg.camera_trunk_depth, cfg.camera_num_heads
    Dhc = 2 * cfg.embed_dim // Hc
    # The camera head runs in float32 whatever the model dtype (upstream disables autocast for the heads).
    camera = CameraCache(k=jnp.zeros((D, Hc, Cc, Dhc), jnp.float32), v=jnp.zeros((D, Hc, Cc, Dhc), jnp.float32),
                         valid=jnp.zeros((Cc,), bool), frame_id=jnp.full((Cc,), -1, jnp.int32),
                         iteration=jnp.full((Cc,), -1, jnp.int32))
    return kv, camera


def cache_bytes(state: "StreamState") -> dict[str, int]:
    """Allocated bytes by part (static: the bound holds whatever the stream does)."""
    size = lambda tree: sum(int(x.nbytes) for x in jax.tree_util.tree_leaves(tree))
    kv = state.kv
    return {"kv_keys_values": size((kv.k, kv.v)), "kv_metadata": size((kv.valid, kv.frame_id, kv.token_id)),
            "eviction_scores": size((state.eviction.cum, state.eviction.exposure)),
            "camera_cache": size(state.camera)}


def free_slots(valid: Bool[Array, "C"], count: int) -> Int[Array, "count"]:
    """The first ``count`` free slots (index C, out of range, where fewer are free: such writes are dropped)."""
    return jnp.nonzero(~valid, size=count, fill_value=valid.shape[0])[0]


ATTENTION_KERNELS = ("auto", "blocked", "cpu", "flash")
# Keys per block of the blocked attention when the capacity allows it (capacities above the stream's key_block
# are multiples of it, so of this too). Measured on one core, 6 heads x 1041 queries over 16 frames of keys:
# blocks of 1024 / 512 / 256 / 128 keys took 391 / 322 / 306 / 299 ms (428 / 334 / 309 / 299 on a rerun), with
# the statistic 575 / 489 / 460 / 441: a [heads, queries, block] tile that stays in cache beats fewer, larger
# steps. 256 keeps the scan short and skips empty cache space at a finer grain.
ATTENTION_BLOCK = 256


def attention_block(capacity: int, key_block: int) -> int:
    """The block the cache attention runs with: ATTENTION_BLOCK where it divides the capacity, else one block
    of min(key_block, capacity) keys (as small caches are not rounded)."""
    if capacity > ATTENTION_BLOCK and capacity % ATTENTION_BLOCK == 0:
        return ATTENTION_BLOCK
    return min(key_block, capacity)


def resolve_kernel(kernel: str = "auto") -> str:
    """The form ``kernel`` stands for on the platform being built for (``hardware.target_platform``): "auto" is
    "flash" on GPU/TPU and "cpu" on the CPU (where the C++ kernel cannot run these operands, blocked: decided at
    trace time), or "blocked" where the self-check turned that kernel off (``hardware.building_for``)."""
    if kernel not in ATTENTION_KERNELS:
        raise ValueError(f"attention kernel must be one of {ATTENTION_KERNELS}, got {kernel!r}")
    if kernel != "auto":
        return kernel
    chosen = "cpu" if hardware.target_platform() == "cpu" else "flash"
    return chosen if hardware.kernel_enabled(chosen) else "blocked"


def cache_attention_fn(kernel: str = "auto"):
    """The attention over the cache: ``"blocked"`` (``layers.blocked_attention``, XLA ops), ``"cpu"`` (the C++
    kernel of ``kernels.cpu_attention``, built on first use), ``"flash"`` (the Pallas kernel, statistic from the
    same kernel: Triton on GPU, Mosaic on TPU, interpret mode on CPU, for tests) or ``"auto"``
    (``resolve_kernel``). All have the same contract and, in float32, give the same tokens (a bf16 cache on AMX
    runs bf16 arithmetic, as torch's does)."""
    chosen = resolve_kernel(kernel)
    if chosen == "blocked":
        return layers.blocked_attention
    if chosen == "flash":
        return flash_for(hardware.target_platform())
    from evict3r_jax.kernels import cpu_attention

    return cpu_attention.cache_attention if kernel == "cpu" else _cpu_attention_or_blocked


def flash_for(platform: str):
    """The Pallas kernel compiled for ``platform`` (interpret mode for "cpu"), with the blocked form's contract."""
    from evict3r_jax.kernels import flash_attention as fa

    if platform == "cpu":
        return functools.partial(fa.flash_attention, interpret=True)
    target = "tpu" if platform == "tpu" else "gpu"
    if hardware.host_platform() == platform:
        return functools.partial(fa.flash_attention, interpret=False, target=target)

    # Built on another host (lowering only): the public entry refuses a compiled kernel on a CPU backend, where
    # it could not run; the jitted kernel itself lowers for any platform.
    def lowered(q, k, v, allowed, block, with_key_totals):
        return fa._flash_attention(q, k, v, allowed, block=block, with_key_totals=bool(with_key_totals),
                                   block_q=None, block_k=None, interpret=False, target=target, num_warps=None,
                                   num_stages=None)

    return lowered


def _cpu_attention_or_blocked(q, k, v, allowed, block: int, with_key_totals: bool):
    """CPU "auto": decided at trace time from the operands' head size and dtypes."""
    from evict3r_jax.kernels import cpu_attention

    if cpu_attention.fits(q, k, v):
        return cpu_attention.cache_attention(q, k, v, allowed, block, with_key_totals)
    return layers.blocked_attention(q, k, v, allowed, block, with_key_totals)


def layer_attention_fn(kernel: str = "auto"):
    """``cache_attention_fn(kernel)`` over one layer of the stored cache: (q [h, m, d], k and v [L, h, C, Dh] as
    stored, valid [L, C], layer, block, with_key_totals). The CPU kernel reads the layer where it lies (a layer
    sliced out of the cache is a copy: at 14336 slots about 40 ms a step on the mid config); the other forms take
    it sliced out."""
    attention = cache_attention_fn(kernel)

    def sliced(q, k, v, valid, layer, block, with_key_totals):
        return attention(q, from_storage(k[layer]), from_storage(v[layer]), valid[layer], block, with_key_totals)

    if resolve_kernel(kernel) != "cpu":
        return sliced
    from evict3r_jax.kernels import cpu_attention

    def in_place(q, k, v, valid, layer, block, with_key_totals):
        values = [jax.ShapeDtypeStruct(x.shape[1:], value_dtype(x.dtype)) for x in (k, v)]
        if kernel == "cpu" or cpu_attention.fits(q, *values):  # "cpu" raises its own error where it cannot run
            return cpu_attention.cache_attention_at(q, k, v, valid, layer, block, with_key_totals)
        return sliced(q, k, v, valid, layer, block, with_key_totals)

    return in_place


def global_attention_over_cache(frame_index: Int[Array, ""], key_block: int, with_stats: bool,
                                kernel: str = "auto"):
    """Streaming global attention: write the frame's keys/values into free slots, attend over all valid slots.

    The attention state is (cache, stats [L, C]); with ``with_stats`` each layer's row of ``stats`` receives
    the per-key statistic of this step, computed blockwise and exactly (``cache_attention_fn(kernel)``).
    """
    attention = layer_attention_fn(kernel)

    def core(q, k, v, layer, state):
        kv, stats = state
        n = q.shape[-2]
        slots = free_slots(kv.valid[layer], n)
        kv = KVCache(
            k=kv.k.at[layer, :, slots].set(to_storage(jnp.swapaxes(k[0], 0, 1), kv.k.dtype), mode="drop"),
            v=kv.v.at[layer, :, slots].set(to_storage(jnp.swapaxes(v[0], 0, 1), kv.v.dtype), mode="drop"),
            valid=kv.valid.at[layer, slots].set(True, mode="drop"),
            frame_id=kv.frame_id.at[layer, slots].set(frame_index, mode="drop"),
            token_id=kv.token_id.at[layer, slots].set(jnp.arange(n, dtype=jnp.int32), mode="drop"),
        )
        capacity = kv.valid.shape[1]
        # The cache in its own dtype: each attention form reads a bf16 cache as it needs it.
        out, totals = attention(q[0], kv.k, kv.v, kv.valid, layer, attention_block(capacity, key_block), with_stats)
        if with_stats:
            stats = stats.at[layer].set(totals)
        return out[None], (kv, stats)

    return core


def claim_camera_slots(cam: CameraCache, iterations: int):
    """Slots for this frame's iteration tokens: free ones, else those of the oldest frame after frame 0.

    The claimed slots are cleared first, so no iteration of this frame attends to a dropped frame's tokens.
    Returns (cache, slots [iterations], the frame id dropped to make room or -1).
    """
    enough_free = (~cam.valid).sum() >= iterations
    victim_frame = jnp.min(jnp.where(cam.valid & (cam.frame_id > 0), cam.frame_id, jnp.iinfo(jnp.int32).max))
    victim_slots = jnp.nonzero(cam.valid & (cam.frame_id == victim_frame), size=iterations,
                               fill_value=cam.valid.shape[0])[0]
    slots = jnp.where(enough_free, free_slots(cam.valid, iterations), victim_slots)
    cam = dataclasses.replace(cam, valid=cam.valid.at[slots].set(False, mode="drop"))
    return cam, slots, jnp.where(enough_free, -1, victim_frame)


def camera_attention_over_cache(slots: Int[Array, "iterations"], frame_index: Int[Array, ""], mode: str):
    """The streaming camera-trunk attention.

    ``mode="upstream"`` reproduces upstream ``inference()``: iteration k of frame t sees every cached iteration
    token of earlier frames and iterations 0..k of frame t. ``"per_iteration"`` lets iteration k see only
    iteration-k tokens, which equals the clip forward.
    """
    if mode not in CAMERA_MODES:
        raise ValueError(f"camera cache mode must be one of {CAMERA_MODES}, got {mode!r}")

    def core(q, k, v, block, it, cam: CameraCache):
        slot = slots[it]
        cam = CameraCache(
            k=cam.k.at[block, :, slot].set(k[0, :, 0].astype(cam.k.dtype), mode="drop"),
            v=cam.v.at[block, :, slot].set(v[0, :, 0].astype(cam.v.dtype), mode="drop"),
            valid=cam.valid.at[slot].set(True, mode="drop"),
            frame_id=cam.frame_id.at[slot].set(frame_index, mode="drop"),
            iteration=cam.iteration.at[slot].set(it, mode="drop"),
        )
        allowed = cam.valid if mode == "upstream" else cam.valid & (cam.iteration == it)
        out = layers.attend(q[0], cam.k[block].astype(q.dtype), cam.v[block].astype(q.dtype), allowed[None, :])
        return out[None], cam

    return core


def retained_token_mask(kv: KVCache, num_frames: int, tokens_per_frame: int) -> Bool[Array, "L F N"]:
    """Which tokens of which frame each layer still holds: [layer, frame, token in frame], for pictures."""
    L = kv.valid.shape[0]
    flat = jnp.where(kv.valid, kv.frame_id * tokens_per_frame + kv.token_id, num_frames * tokens_per_frame)
    mask = jnp.zeros((L, num_frames * tokens_per_frame), bool)
    mask = jax.vmap(lambda m, i: m.at[i].set(True, mode="drop"))(mask, flat)
    return mask.reshape(L, num_frames, tokens_per_frame)
