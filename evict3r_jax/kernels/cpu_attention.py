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
from jaxtyping import Array, Bool, Float

from evict3r_jax import hardware

logger = logging.getLogger("evict3r_jax.kernels")

SOURCE = Path(__file__).with_name("cpu_attention.cc")
TARGET = "evict3r_cache_attention"            # keys and values f32
TARGET_BF16 = "evict3r_cache_attention_bf16"  # keys and values bf16 (q is f32 in both)
DTYPES = (jnp.float32, jnp.bfloat16)
HEAD_DIMS = (16, 32, 64, 128)
# The target: this CPU by default; EVICT3R_KERNEL_MARCH (a gcc -march value) builds for another one, e.g.
# x86-64 (SSE2: the 4-float vectors of NEON builds), which the tests use to check the other vector widths.
MARCH = os.environ.get("EVICT3R_KERNEL_MARCH", "native")
FLAGS = ("-O3", f"-march={MARCH}", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-w")


def _library_path(compiler: str) -> Path:
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout
    import jaxlib

    parts = [SOURCE.read_text(), " ".join(FLAGS), version, jaxlib.__version__, hardware.cpu_flags_line()]
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]
    root = Path(os.environ.get("EVICT3R_KERNEL_CACHE", Path.home() / ".cache" / "evict3r_jax" / "kernels"))
    return root.expanduser() / f"cpu_attention-{key}.so"


def _build(compiler: str, destination: Path) -> None:
    destination.parent.mkdir(parents=True, exist_ok=True)
    # Compile to a private name and rename: concurrent processes never load a half-written library.
    fd, staging = tempfile.mkstemp(suffix=".so", dir=destination.parent)
    os.close(fd)
    try:
        cmd = [compiler, *FLAGS, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", staging, "-lpthread"]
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
            logger.info("building the CPU attention kernel into %s", path)
            _build(compiler, path)
        library = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.Evict3rCacheAttention), platform="cpu")
        jax.ffi.register_ffi_target(TARGET_BF16, jax.ffi.pycapsule(library.Evict3rCacheAttentionBf16),
                                    platform="cpu")
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        logger.warning("CPU attention kernel unavailable, using the XLA blocked attention: %s", error)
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


def _call(q, k, v, allowed, *, with_key_totals: bool):
    """q in f32 (small: one frame); keys and values as they are if both are bf16, else in f32; the output in
    q's dtype."""
    c = k.shape[1]
    out_types = (jax.ShapeDtypeStruct(q.shape, jnp.float32),
                 jax.ShapeDtypeStruct((c if with_key_totals else 0,), jnp.float32))
    if k.dtype == v.dtype == jnp.bfloat16:  # as their bits: a cache's bitcast from its uint16 storage folds away
        target, k, v = TARGET_BF16, *(jax.lax.bitcast_convert_type(x, jnp.uint16) for x in (k, v))
    else:
        target, k, v = TARGET, k.astype(jnp.float32), v.astype(jnp.float32)
    out, totals = jax.ffi.ffi_call(target, out_types)(
        q.astype(jnp.float32), k, v, allowed.astype(jnp.bool_), with_totals=with_key_totals, threads=_threads())
    return out.astype(q.dtype), (totals if with_key_totals else None)


@functools.cache
def _kernel_fn(with_key_totals: bool):
    from evict3r_jax.layers import map_over_members

    fn = jax.custom_batching.custom_vmap(functools.partial(_call, with_key_totals=with_key_totals))
    fn.def_vmap(functools.partial(map_over_members, fn))  # a sweep: one call per member
    return fn


def cache_attention(q: Float[Array, "h m d"], k: Float[Array, "h c d"], v: Float[Array, "h c d"],
                    allowed: Bool[Array, "c"], block: int, with_key_totals: bool):
    """(output [h, m, d], key totals [c] or None), as layers.blocked_attention; ``block`` is unused (the
    kernel gathers the allowed keys and works in its own chunks). Inference only: no derivative."""
    del block
    if not fits(q, k, v):
        raise ValueError(f"the CPU attention kernel cannot run head dimension {q.shape[-1]} in {q.dtype} "
                         f"({unavailable_reason() or 'f32/bf16 and head dimension in ' + str(HEAD_DIMS) + ' only'})")
    return _kernel_fn(with_key_totals)(q, k, v, allowed)


def attention(q: Float[Array, "... h m d"], k: Float[Array, "... h c d"],
              v: Float[Array, "... h c d"]) -> Float[Array, "... h m d"]:
    """Unmasked attention (every key allowed, no statistic): leading axes and heads are independent, so they
    are folded into the kernel's head axis. Use ``layers.attend``, which adds the derivative."""
    m, d = q.shape[-2:]
    c = k.shape[-2]
    out, _ = _kernel_fn(False)(q.reshape(-1, m, d), k.reshape(-1, c, d), v.reshape(-1, c, d),
                               jnp.ones((c,), jnp.bool_))
    return out.reshape(q.shape)
