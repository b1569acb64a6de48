"""What this machine gives the model: backend, devices, versions, the attention path of each use, and a
numerical self-check of every kernel those paths select against its XLA reference.

    evict3r-jax doctor            # a report; exit status 0 when every selected kernel agrees with XLA
    evict3r-jax doctor --json     # the same as one JSON object

``failed_kernels()`` is the self-check ``stream.make_step(..., attention="auto")`` consults: a kernel that fails
to compile or to agree is turned off there (its XLA form runs instead), with one warning naming the reason.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform as platform_lib
import sys
import warnings
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import cache, hardware, layers

# Relative error (max |kernel - reference| / max |reference|) a kernel may have against exact (float64) attention
# of the same operands: float32 allows TF32-class dots, bf16 its rounding of p and of the output.
TOLERANCE = {"float32": 5e-3, "bfloat16": 5e-2}
# Small shapes of the check: two heads, a ragged query count, a cache with empty slots, head dim 64 (the 1B's).
HEADS, QUERIES, SLOTS, HEAD_DIM, BLOCK = 2, 37, 256, 64, 128


@dataclass(frozen=True)
class Path:
    """The form one use of attention takes on this platform, and why."""

    use: str          # "cache attention", "cache attention + statistic", "unmasked attention"
    dtype: str
    kernel: str       # "flash", "cpu", "blocked", "cudnn", "xla", "einsum"
    why: str


@dataclass(frozen=True)
class Check:
    """A selected kernel against its XLA reference at small shapes."""

    kernel: str
    use: str
    dtype: str
    rel_error: float | None   # None when the kernel did not run
    ok: bool
    error: str = ""           # why it failed (compile error, or the error above the tolerance)


def _operands(dtype, seed: int = 0):
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.standard_normal(shape), dtype) for shape in
               ((HEADS, QUERIES, HEAD_DIM), (HEADS, SLOTS, HEAD_DIM), (HEADS, SLOTS, HEAD_DIM)))
    allowed = jnp.asarray(rng.random(SLOTS) < 0.6).at[SLOTS // 2:].set(False)  # an empty half: skipped blocks
    return q, k, v, allowed


def _why_cache(kernel: str, platform: str, dtype) -> str:
    if kernel == "flash":
        return {"tpu": "Pallas kernel compiled by Mosaic (TPU)"}.get(platform, "Pallas kernel compiled by Triton (GPU)")
    if kernel == "cpu":
        return "C++ kernel (kernels/cpu_attention), built and fits f32/bf16 at head dim 64"
    if not hardware.kernel_enabled("flash" if platform != "cpu" else "cpu"):
        return "the kernel failed its self-check: XLA blocked form"
    from evict3r_jax.kernels import cpu_attention

    reason = cpu_attention.unavailable_reason() if platform == "cpu" else None
    return f"XLA blocked form ({reason or 'the C++ kernel cannot run these operands'})"


def _why_unmasked(kernel: str, platform: str, dtype) -> str:
    if kernel == "cudnn":
        return f"jax.nn.dot_product_attention(implementation='cudnn'), cuDNN {hardware.cudnn_version()}"
    if kernel == "xla":
        if platform == "cuda" and hardware.cudnn_version() is None:
            return "dot_product_attention's XLA form: cuDNN not found"
        if not hardware.kernel_enabled("cudnn"):
            return "dot_product_attention's XLA form: cuDNN failed its self-check"
        return "dot_product_attention's XLA form: cuDNN needs bf16/fp16 and a head dim that is a multiple of 8 <= 128"
    if kernel == "cpu":
        return "C++ kernel (kernels/cpu_attention)"
    return "einsum/softmax form, fused by XLA"


def attention_paths(platform: str | None = None, dtypes=("float32", "bfloat16"), disabled=frozenset()) -> list[Path]:
    """The form each use of attention takes when a step is built for ``platform`` (None: this host), per dtype,
    with the reason, for head dim 64 (the 1B model's); ``disabled``: kernels turned off (``failed_kernels``)."""
    paths = []
    with hardware.building_for(platform, disabled):
        platform = hardware.target_platform()
        for name in dtypes:
            dtype = jnp.dtype(name)
            q, k, v, _ = (jax.ShapeDtypeStruct(x.shape, dtype) for x in _operands(jnp.float32))
            kernel = cache.resolve_kernel("auto")
            if kernel == "cpu":
                from evict3r_jax.kernels import cpu_attention

                kernel = "cpu" if cpu_attention.fits(q, k, v) else "blocked"
            for use in ("cache attention", "cache attention + statistic"):
                paths.append(Path(use, name, kernel, _why_cache(kernel, platform, dtype)))
            unmasked = layers.unmasked_kernel(q, k, v)
            paths.append(Path("unmasked attention", name, unmasked, _why_unmasked(unmasked, platform, dtype)))
    return paths


def _relative_error(got, want) -> float:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-30))


def _reference(q, k, v, allowed):
    """Softmax attention and the per-key statistic (sum over queries of the head-mean probability) in float64."""
    q, k, v = (np.asarray(x.astype(jnp.float32), np.float64) for x in (q, k, v))
    logits = np.einsum("hmd,hcd->hmc", q, k) / np.sqrt(q.shape[-1])
    if allowed is not None:
        logits = np.where(np.asarray(allowed)[None, None], logits, -np.inf)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("hmc,hcd->hmd", p, v), p.mean(0).sum(0)


def _cache_kernel_run(kernel: str, with_stats: bool, dtype):
    q, k, v, allowed = _operands(dtype)
    with hardware.building_for(None):
        fn = cache.cache_attention_fn(kernel)
    out, totals = jax.jit(lambda *a: fn(*a, BLOCK, with_stats))(q, k, v, allowed)
    ref_out, ref_totals = _reference(q, k, v, allowed)
    errors = [_relative_error(out, ref_out)]
    if with_stats:
        errors.append(_relative_error(totals, ref_totals))
    return max(errors)


def _unmasked_kernel_run(kernel: str, dtype):
    q, k, v, _ = _operands(dtype, seed=1)
    if kernel == "cudnn":
        fn = lambda q, k, v: layers.fused_attention(q, k, v, implementation="cudnn")  # noqa: E731
    else:
        fn = layers._cpu_kernel_attention
    return _relative_error(jax.jit(fn)(q, k, v), _reference(q, k, v, None)[0])


def _check(kernel: str, use: str, dtype: str, run) -> Check:
    try:
        error = run()
    except Exception as failure:  # noqa: BLE001 - any compile or runtime failure turns the kernel off
        return Check(kernel, use, dtype, None, False, f"{type(failure).__name__}: {str(failure)[:300]}")
    ok = bool(np.isfinite(error) and error <= TOLERANCE[dtype])
    return Check(kernel, use, dtype, error, ok, "" if ok else f"relative error {error:.2e} above {TOLERANCE[dtype]}")


def self_check(paths: list[Path] | None = None) -> list[Check]:
    """Run every kernel (not XLA form) the host's paths select, once per (kernel, use, dtype), at small shapes."""
    checks = []
    for path in paths if paths is not None else attention_paths():
        dtype = jnp.dtype(path.dtype)
        if path.kernel in ("flash", "cpu") and path.use.startswith("cache"):
            stats = path.use.endswith("statistic")
            checks.append(_check(path.kernel, path.use, path.dtype,
                                 functools.partial(_cache_kernel_run, path.kernel, stats, dtype)))
        elif path.kernel in ("cudnn", "cpu"):
            checks.append(_check(path.kernel, path.use, path.dtype,
                                 functools.partial(_unmasked_kernel_run, path.kernel, dtype)))
    return checks


# The kernels ``failed_kernels`` checks before a step uses them: those compiled by the user's toolchain and
# device (Triton or Mosaic, cuDNN) and the CPU's C++ kernels (built by this machine's compiler; one failing
# turns the library off, the eviction's C++ selection with it).
CHECKED_KERNELS = ("flash", "cudnn", "cpu")


def failures(checks: list[Check]) -> dict[str, str]:
    """{kernel: the first failure's reason} over ``checks``."""
    failed = {}
    for check in checks:
        if not check.ok:
            failed.setdefault(check.kernel, f"{check.use}, {check.dtype}: {check.error}")
    return failed


@functools.cache
def kernel_failures() -> dict[str, str]:
    """{kernel: why} for the kernels of ``CHECKED_KERNELS`` that this host's paths select and that fail the
    self-check (run once per process), each warned about once: what ``stream.make_step(..., attention="auto")``
    turns off."""
    paths = [p for p in attention_paths() if p.kernel in CHECKED_KERNELS]
    failed = failures(self_check(paths)) if paths else {}
    for kernel, reason in failed.items():
        warnings.warn(f"attention kernel {kernel!r} failed its self-check ({reason}); using its XLA form instead",
                      RuntimeWarning, stacklevel=4)
    return failed


def failed_kernels() -> frozenset:
    """The kernels ``kernel_failures`` turned off."""
    return frozenset(kernel_failures())


def run_entry(dtype: str) -> dict:
    """What a run's summary says about its attention: {use: kernel} on this host for ``dtype`` after the
    self-check, and the kernels that fell back to XLA with the reason."""
    failed = kernel_failures()
    paths = attention_paths(dtypes=(dtype,), disabled=frozenset(failed))
    return {"platform": hardware.host_platform(), "paths": {p.use: p.kernel for p in paths}, "fallbacks": failed}


def _versions() -> dict:
    import jaxlib

    versions = {"python": platform_lib.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__}
    try:
        from jax._src.lib import cuda_versions
    except ImportError:
        cuda_versions = None
    if cuda_versions is not None:
        for name in ("cuda_runtime_get_version", "cuda_driver_get_version", "cudnn_get_version"):
            try:
                versions[name.removesuffix("_get_version")] = int(getattr(cuda_versions, name)())
            except Exception:  # noqa: BLE001 - a plugin without that library
                versions[name.removesuffix("_get_version")] = None
    return versions


def _devices() -> list[dict]:
    devices = []
    for device in jax.devices():
        try:
            stats = device.memory_stats() or {}
        except Exception:  # noqa: BLE001 - backends without memory stats
            stats = {}
        devices.append({"device": str(device), "kind": device.device_kind, "bytes_limit": stats.get("bytes_limit"),
                        "bytes_in_use": stats.get("bytes_in_use")})
    return devices


def report() -> dict:
    """Everything ``evict3r-jax doctor`` prints, as plain data; ``ok`` is whether every check passed."""
    from evict3r_jax.kernels import cpu_attention

    paths = attention_paths()
    checks = self_check(paths)
    reason = cpu_attention.unavailable_reason()
    return {"backend": jax.default_backend(), "platform": hardware.host_platform(), "devices": _devices(),
            "versions": _versions(), "cpu_kernels": {"built": reason is None, "reason": reason},
            "paths": [asdict(p) for p in paths], "checks": [asdict(c) for c in checks],
            "ok": all(c.ok for c in checks)}


def format_report(data: dict) -> str:
    lines = [f"backend   {data['backend']} ({data['platform']})"]
    for d in data["devices"]:
        memory = f", {d['bytes_limit'] / 2**30:.1f} GiB" if d["bytes_limit"] else ""
        lines.append(f"device    {d['device']} [{d['kind']}]{memory}")
    lines.append("versions  " + ", ".join(f"{k} {v}" for k, v in data["versions"].items()))
    cpu = data["cpu_kernels"]
    lines.append(f"cpu kernels {'built' if cpu['built'] else 'not built: ' + str(cpu['reason'])}")
    lines.append("attention paths (head dim 64):")
    for p in data["paths"]:
        lines.append(f"  {p['use']:<28} {p['dtype']:<9} {p['kernel']:<8} {p['why']}")
    lines.append("self-check against XLA (relative error):")
    if not data["checks"]:
        lines.append("  no kernels selected: every path is an XLA form")
    for c in data["checks"]:
        error = "did not run" if c["rel_error"] is None else f"{c['rel_error']:.2e}"
        lines.append(f"  {c['kernel']:<6} {c['use']:<28} {c['dtype']:<9} {error:<10} "
                     f"{'ok' if c['ok'] else 'FAILED: ' + c['error']}")
    lines.append("all checks passed" if data["ok"] else "some kernels failed: runs use their XLA forms")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="evict3r-jax doctor", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    args = parser.parse_args(argv)
    data = report()
    print(json.dumps(data) if args.json else format_report(data))
    return 0 if data["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
