"""What the machine's CPU can do, where the fastest form of an operation depends on it (read once per process)."""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

import jax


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


@functools.cache
def fast_bf16_matmul() -> bool:
    """Whether a bf16 x bf16 -> f32 dot beats an f32 dot on the default backend.

    True on GPU/TPU and on CPUs with AMX-BF16 (XLA sends such dots to AMX tiles: 5-6x the f32 rate, measured).
    False on other CPUs: on AVX2 (AMD EPYC) XLA emulates the bf16 dot, 1.3-1.9x slower than f32 (measured).
    ``EVICT3R_BF16_MATMUL=native|f32`` overrides the choice.
    """
    choice = os.environ.get("EVICT3R_BF16_MATMUL", "")
    if choice in ("native", "f32"):
        return choice == "native"
    if choice:
        raise ValueError(f"EVICT3R_BF16_MATMUL must be 'native' or 'f32', got {choice!r}")
    if jax.default_backend() != "cpu":
        return True
    return "amx_bf16" in cpu_flags_line().split()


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
