"""What the machine's CPU can do, where the fastest form of an operation depends on it (read once per process)."""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import os
import platform
from pathlib import Path

import jax

# The platforms a step can be built for (``jax.jit(...).lower(lowering_platforms=...)`` names).
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


@dataclasses.dataclass(frozen=True)
class Target:
    """What a step is being traced for: the platform, and the kernels its self-check turned off there."""

    platform: str
    disabled: frozenset = frozenset()   # kernel names ("flash", "cudnn", "cpu") that fell back to XLA


_TARGET: contextvars.ContextVar[Target | None] = contextvars.ContextVar("evict3r_target", default=None)


@functools.cache
def host_platform() -> str:
    """The default backend's platform in ``PLATFORMS`` terms ("gpu" becomes "cuda" or "rocm")."""
    backend = jax.default_backend()
    if backend == "gpu":
        version = str(getattr(jax.devices()[0].client, "platform_version", "")).lower()
        return "rocm" if "rocm" in version else "cuda"
    return backend


def check_platform(name: str) -> str:
    if name not in PLATFORMS:
        raise ValueError(f"platform must be one of {PLATFORMS}, got {name!r}")
    return name


def target() -> Target:
    """The target of the step being traced: the one ``building_for`` set, else the host's, nothing disabled."""
    return _TARGET.get() or Target(host_platform())


def target_platform() -> str:
    """The platform kernels are chosen for while tracing (``building_for``'s, else the host's)."""
    return target().platform


def kernel_enabled(name: str) -> bool:
    return name not in target().disabled


def is_gpu(name: str) -> bool:
    return name in ("cuda", "rocm")


@contextlib.contextmanager
def building_for(platform_name: str | None, disabled=frozenset()):
    """Trace under this to choose every kernel for ``platform_name`` (None: the host's) whatever the host is:
    a step traced for "cuda" on a CPU holds the Triton kernel, not the interpret-mode one or a CPU custom call.
    Read at trace time, so enter it inside the jitted function (``stream.make_step(platform=...)`` does)."""
    token = _TARGET.set(Target(check_platform(platform_name or host_platform()), frozenset(disabled)))
    try:
        yield
    finally:
        _TARGET.reset(token)


@functools.cache
def cudnn_version() -> int | None:
    """cuDNN's version as jax sees it (e.g. 91000), None without the CUDA plugin (a CPU-only jaxlib)."""
    try:
        from jax._src.lib import cuda_versions
    except ImportError:
        return None
    if cuda_versions is None:
        return None
    try:
        return int(cuda_versions.cudnn_get_version())
    except Exception:  # noqa: BLE001 - a plugin without a loadable cuDNN
        return None


@functools.cache
def cpu_flags_line() -> str:
    """The CPU's feature line of /proc/cpuinfo ("flags" on x86, "Features" on ARM), else the processor's name."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def fast_bf16_matmul() -> bool:
    """Whether a bf16 x bf16 -> f32 dot beats an f32 dot on the target platform (``target_platform``).

    True on GPU/TPU and on CPUs with AMX-BF16 (XLA sends such dots to AMX tiles: 5-6x the f32 rate, measured).
    False on other CPUs: on AVX2 (AMD EPYC) XLA emulates the bf16 dot, 1.3-1.9x slower than f32 (measured); on an
    AVX-512 EPYC (Zen 5) the whole mid step with native bf16 dots ran 1.08x slower than in f32.
    ``EVICT3R_BF16_MATMUL=native|f32`` overrides the choice.
    """
    return _fast_bf16_matmul_on(target_platform())


@functools.cache
def _fast_bf16_matmul_on(platform_name: str) -> bool:
    choice = os.environ.get("EVICT3R_BF16_MATMUL", "")
    if choice in ("native", "f32"):
        return choice == "native"
    if choice:
        raise ValueError(f"EVICT3R_BF16_MATMUL must be 'native' or 'f32', got {choice!r}")
    if platform_name != "cpu":
        return True
    return "amx_bf16" in cpu_flags_line().split()


fast_bf16_matmul.cache_clear = _fast_bf16_matmul_on.cache_clear  # the choice is read once per platform


def release_free_heap() -> bool:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim``); False where there is no glibc.

    Compiling the step leaves hundreds of MiB of freed LLVM/XLA memory in the heap, still resident: mid's step at
    P = 0.1 (a 4096-token cache) took the process from 451 to 1056 MiB. Trimmed once after the compile (about
    0.2 s) it fell to 717 MiB, and 16 streamed frames then peaked at 871 MiB instead of 1262, so the compile itself
    is the process peak. Call it after compiling, not per frame.
    """
    import ctypes
    import ctypes.util

    if platform.system() != "Linux":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim(0)
    return True
