"""The CPU attention kernel over the key cache: cpu_attention.cc built on first use and called through the XLA FFI.

``cache_attention(q, k, v, allowed, block, with_key_totals)`` has the contract of ``layers.blocked_attention``
(output [h, m, d] and Evict3R's per-key totals [c]) and is what ``cache.cache_attention_fn("auto")`` picks on
the CPU when ``fits()``: f32 or bf16 operands (a bf16 cache is read as its bits: on AMX tiles where the CPU has
them and the head size is a multiple of 32, else widened to f32 as it is packed), head dimension 16/32/64/128,
a C++ compiler on the PATH (``$CXX`` or g++).
Otherwise the blocked XLA attention is used, with the same results. The library is compiled once per source,
compiler, jaxlib and CPU (``-march=native``) into ``$EVICT3R_KERNEL_CACHE`` (default ~/.cache/evict3r_jax/kernels).

Environment: ``EVICT3R_CPU_KERNEL=0`` turns the kernel off; ``EVICT3R_CPU_THREADS=N`` sets its threads (default:
the CPUs this process may run on; the benchmarks' ``--threads`` sets it).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from evict3r_jax import hardware

logger = logging.getLogger("evict3r_jax.kernels")

# One library holds the CPU kernels: this attention and the eviction's selection (cpu_select.py).
SOURCES = (Path(__file__).with_name("cpu_attention.cc"), Path(__file__).with_name("cpu_select.cc"))
TARGET = "evict3r_cache_attention"            # keys and values f32
TARGET_BF16 = "evict3r_cache_attention_bf16"  # keys and values bf16 (q is f32 in both)
TARGET_SELECT = "evict3r_evict_select"        # eviction.evict's kept slots
DTYPES = (jnp.float32, jnp.bfloat16)
HEAD_DIMS = (16, 32, 64, 128)
# The target: this CPU by default; EVICT3R_KERNEL_MARCH (a gcc -march value) builds for another one, e.g.
# x86-64 (SSE2: the 4-float vectors of NEON builds), which the tests use to check the other vector widths.
MARCH = os.environ.get("EVICT3R_KERNEL_MARCH", "native")
FLAGS = ("-O3", f"-march={MARCH}", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-w")


def _library_path(compiler: str) -> Path:
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout
    import jaxlib

    parts = [*(source.read_text() for source in SOURCES), " ".join(FLAGS), version, jaxlib.__version__,
             hardware.cpu_flags_line()]
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]
    root = Path(os.environ.get("EVICT3R_KERNEL_CACHE", Path.home() / ".cache" / "evict3r_jax" / "kernels"))
    return root.expanduser() / f"cpu_attention-{key}.so"


def _build(compiler: str, destination: Path) -> None:
    destination.parent.mkdir(parents=True, exist_ok=True)
    # Compile to a private name and rename: concurrent processes never load a half-written library.
    fd, staging = tempfile.mkstemp(suffix=".so", dir=destination.parent)
    os.close(fd)
    try:
        cmd = [compiler, *FLAGS, "-I", jax.ffi.include_dir(), *map(str, SOURCES), "-o", staging, "-lpthread"]
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{result.stderr[-2000:]}")
        os.replace(staging, destination)
    finally:
        if os.path.exists(staging):
            os.unlink(staging)


@functools.cache
def _load() -> str | None:
    """Build (once) and register the kernel; the reason it is unavailable, or None when it is registered."""
    if os.environ.get("EVICT3R_CPU_KERNEL", "1") == "0":
        return "turned off by EVICT3R_CPU_KERNEL=0"
    compiler = shutil.which(os.environ.get("CXX", "g++"))
    if compiler is None:
        return "no C++ compiler on the PATH (set CXX)"
    try:
        path = _library_path(compiler)
        if not path.exists():
            logger.info("building the CPU kernels into %s", path)
            _build(compiler, path)
        library = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.Evict3rCacheAttention), platform="cpu")
        jax.ffi.register_ffi_target(TARGET_BF16, jax.ffi.pycapsule(library.Evict3rCacheAttentionBf16),
                                    platform="cpu")
        jax.ffi.register_ffi_target(TARGET_SELECT, jax.ffi.pycapsule(library.Evict3rEvictSelect), platform="cpu")
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        logger.warning("CPU kernels unavailable, using the XLA forms (blocked attention, sort): %s", error)
        return str(error)
    return None


def unavailable_reason() -> str | None:
    return _load()


def available(head_dim: int, dtype) -> bool:
    """Whether the kernel can run this attention (and is built and registered)."""
    return head_dim in HEAD_DIMS and jnp.dtype(dtype) in DTYPES and _load() is None


def fits(q, k, v) -> bool:
    """Whether the kernel can run attention on these operands (head size and each one's dtype)."""
    return all(available(q.shape[-1], x.dtype) for x in (q, k, v))


def _threads() -> int:
    value = os.environ.get("EVICT3R_CPU_THREADS", "0")
    try:
        return max(0, int(value))
    except ValueError:
        raise ValueError(f"EVICT3R_CPU_THREADS must be a whole number, got {value!r}") from None


def _call(q, k, v, allowed, slab, *, with_key_totals: bool):
    """The custom call: q [M, h, m, d] (f32: small, one frame per member), keys and values [S, h, c, d] as they are
    if both are bf16, else in f32, allowed [S, c], slab [M] (the slab member i attends over); the output in q's
    dtype, the totals [M, c]."""
    members, c = q.shape[0], k.shape[2]
    out_types = (jax.ShapeDtypeStruct(q.shape, jnp.float32),
                 jax.ShapeDtypeStruct((members, c) if with_key_totals else (0,), jnp.float32))
    if k.dtype == v.dtype == jnp.bfloat16:  # as their bits: a cache's bitcast from its uint16 storage folds away
        target, k, v = TARGET_BF16, *(jax.lax.bitcast_convert_type(x, jnp.uint16) for x in (k, v))
    elif k.dtype == v.dtype == jnp.uint16:  # a bf16 cache's storage, passed straight through
        target = TARGET_BF16
    else:
        target, k, v = TARGET, k.astype(jnp.float32), v.astype(jnp.float32)
    out, totals = jax.ffi.ffi_call(target, out_types)(
        q.astype(jnp.float32), k, v, allowed.astype(jnp.bool_), slab.astype(jnp.int32), with_totals=with_key_totals,
        threads=_threads())
    return out.astype(q.dtype), (totals if with_key_totals else None)


def _fold_members(fn, axis_size: int, in_batched, q, k, v, allowed, slab):
    """vmap rule: the sweep's members become more members of one call, and their caches more slabs.

    A batched cache [B, S, h, c, d] is reshaped (no copy) to [B*S, h, c, d], and member i of sweep member b
    reads slab b*S + slab[i]; so no member's layer is sliced out of the stacked cache (a copy of it per layer and
    member cost a third of a four-budget sweep's overhead). Members run one after another, each skipping what
    its own cache does not hold."""
    q_b, k_b, v_b, a_b, s_b = in_batched
    cache_batched = k_b or v_b or a_b
    if cache_batched:  # in practice all three come from the state together; a shared one is broadcast
        k, v, allowed = (x if b else jnp.broadcast_to(x, (axis_size, *x.shape))
                         for x, b in ((k, k_b), (v, v_b), (allowed, a_b)))
        slabs = k.shape[1]
        k, v, allowed = (x.reshape(axis_size * slabs, *x.shape[2:]) for x in (k, v, allowed))
    slab = slab if s_b else jnp.broadcast_to(slab, (axis_size, *slab.shape))
    if cache_batched:
        slab = slab + (jnp.arange(axis_size, dtype=slab.dtype) * slabs)[:, None]
    q = q if q_b else jnp.broadcast_to(q, (axis_size, *q.shape))
    members = q.shape[1]
    out, totals = fn(q.reshape(axis_size * members, *q.shape[2:]), k, v, allowed, slab.reshape(-1))
    out = out.reshape(axis_size, members, *out.shape[1:])
    if totals is not None:
        totals = totals.reshape(axis_size, members, *totals.shape[1:])
    return (out, totals), jax.tree_util.tree_map(lambda _: True, (out, totals))


@functools.cache
def _kernel_fn(with_key_totals: bool):
    fn = jax.custom_batching.custom_vmap(functools.partial(_call, with_key_totals=with_key_totals))
    fn.def_vmap(functools.partial(_fold_members, fn))
    return fn


def _check(q, k, v):
    if not fits(q, k, v):
        raise ValueError(f"the CPU attention kernel cannot run head dimension {q.shape[-1]} in {q.dtype} "
                         f"({unavailable_reason() or 'f32/bf16 and head dimension in ' + str(HEAD_DIMS) + ' only'})")


def cache_attention(q: Float[Array, "h m d"], k: Float[Array, "h c d"], v: Float[Array, "h c d"],
                    allowed: Bool[Array, "c"], block: int, with_key_totals: bool):
    """(output [h, m, d], key totals [c] or None), as layers.blocked_attention; ``block`` is unused (the
    kernel gathers the allowed keys and works in its own chunks). Inference only: no derivative."""
    del block
    _check(q, k, v)
    out, totals = _kernel_fn(with_key_totals)(q[None], k[None], v[None], allowed[None], jnp.zeros((1,), jnp.int32))
    return out[0], (totals[0] if with_key_totals else None)


def cache_attention_at(q: Float[Array, "h m d"], k: Float[Array, "L h c d"], v: Float[Array, "L h c d"],
                       allowed: Bool[Array, "L c"], layer: Int[Array, ""], block: int, with_key_totals: bool):
    """``cache_attention`` over layer ``layer`` of the whole cache, read in place (a layer sliced out of the cache
    is a copy of it: at 14336 slots 40 ms a step). A bf16 cache may be passed as its uint16 storage."""
    del block
    _check(q, *(jax.ShapeDtypeStruct(x.shape, jnp.bfloat16 if x.dtype == jnp.uint16 else x.dtype) for x in (k, v)))
    out, totals = _kernel_fn(with_key_totals)(q[None], k, v, allowed, jnp.asarray(layer, jnp.int32)[None])
    return out[0], (totals[0] if with_key_totals else None)


def attention(q: Float[Array, "... h m d"], k: Float[Array, "... h c d"],
              v: Float[Array, "... h c d"]) -> Float[Array, "... h m d"]:
    """Unmasked attention (every key allowed, no statistic): leading axes and heads are independent, so they
    are folded into the kernel's head axis. Use ``layers.attend``, which adds the derivative."""
    m, d = q.shape[-2:]
    c = k.shape[-2]
    out, _ = _kernel_fn(False)(q.reshape(1, -1, m, d), k.reshape(1, -1, c, d), v.reshape(1, -1, c, d),
                               jnp.ones((1, c), jnp.bool_), jnp.zeros((1,), jnp.int32))
    return out.reshape(q.shape)
