"""The largest cache that fits a memory limit (``run --memory 20GB``, ``--budget auto``), from XLA's memory
analysis of the compiled step rather than from a guess.

What a step holds on the device is its arguments (the parameters, the stream state, the frame), its outputs that
are not written into the donated state, and the temporaries XLA allocates while it runs: ``total`` below, each
read from ``compiled.memory_analysis()``. The parameters and the temporaries are most of it for the 1B model, so
a budget that bounds the cache alone (``--budget 512MB``) does not say whether a run fits a card.

The budget is searched in tokens per layer (``budgets.Budget.tokens``): the cache's capacity, and so the
footprint, only changes at the capacities ``budgets.plan_cache`` rounds to, and each capacity is compiled once.
The first guess takes the temporaries as they are at the smallest budget (the state's bytes are exact from
shapes); later guesses interpolate the temporaries between the measured capacities. A few compiles suffice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

from evict3r_jax.runner.options import RunError
from evict3r_jax.trees import tree_bytes

# --budget auto keeps this share of the free memory back: fragmentation, the outputs' host copies, a viewer.
AUTO_MARGIN = 0.10


@dataclass(frozen=True)
class Footprint:
    """What one compiled step holds on the device, in bytes."""

    parameters: int
    cache: int          # the stream state (KV cache, camera cache, eviction state)
    temporaries: int    # XLA's temporary buffers while the step runs
    total: int          # arguments + outputs not aliased to the donated state + temporaries
    capacity: int       # the cache's slots per layer


@dataclass(frozen=True)
class MemoryPlan:
    """The budget chosen for a limit, and the footprint of its compiled step."""

    limit: int
    where: str                  # what the limit is ("--memory 20GB", "free memory of cuda:0 less 10%")
    tokens_per_layer: int       # the budget (``Budget.tokens``)
    footprint: Footprint
    compiles: int               # steps compiled to find it

    def as_dict(self) -> dict:
        return {"limit_bytes": self.limit, "limit": self.where, "budget_tokens_per_layer": self.tokens_per_layer,
                "compiles": self.compiles, **{f"{k}_bytes" if k != "capacity" else "capacity_tokens_per_layer": v
                                              for k, v in asdict(self.footprint).items()}}

    def describe(self) -> str:
        f = self.footprint
        return (f"memory plan: parameters {gib(f.parameters)}, cache {gib(f.cache)} ({self.tokens_per_layer} "
                f"tokens per layer, capacity {f.capacity}), temporaries {gib(f.temporaries)}, total "
                f"{gib(f.total)} of {gib(self.limit)} ({self.where}; {self.compiles} step(s) compiled to fit)")


def gib(n: int) -> str:
    """Bytes as GiB, or as MiB below 1 GiB (a small model's plan would read 0.00 GiB)."""
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def parse_memory(text: str) -> int:
    """'20GB', '16GiB', '512MB' -> bytes; RunError naming --memory otherwise."""
    from evict3r_jax.budgets import Budget

    try:
        parsed = Budget.parse(str(text))
    except ValueError:
        parsed = None
    if parsed is None or parsed.kind != "bytes":
        raise RunError(f"option --memory {text}: give a size in bytes, e.g. 20GB, 16GiB or 512MB")
    return int(parsed.value)


def free_memory(device) -> tuple[int | None, str]:
    """(bytes this device can still allocate, what they are): the allocator's limit less what is in use (GPU,
    TPU), or the machine's available memory (CPU); None where neither is known."""
    try:
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"free memory of {device}"
    try:
        with open("/proc/meminfo") as meminfo:
            fields = dict(line.split(":", 1) for line in meminfo)
        return int(fields["MemAvailable"].split()[0]) * 1024, "available memory of this machine"
    except (OSError, KeyError, ValueError):
        return None, str(device)


def auto_limit(device) -> tuple[int, str]:
    """The limit of ``--budget auto``: the device's free memory less ``AUTO_MARGIN``."""
    free, where = free_memory(device)
    if free is None:
        raise RunError(f"option --budget auto: {where} does not report its free memory; pass --memory (e.g. 20GB)")
    return int(free * (1 - AUTO_MARGIN)), f"{where} less {AUTO_MARGIN:.0%}"


def step_footprint(step_fn, params, state, frame) -> Footprint:
    """Compile ``step_fn`` for these argument shapes (ShapeDtypeStructs: nothing is allocated) and read its
    footprint from XLA's memory analysis."""
    analysis = step_fn.trace(params, state, frame).lower().compile().memory_analysis()
    total = (analysis.argument_size_in_bytes + analysis.output_size_in_bytes - analysis.alias_size_in_bytes
             + analysis.temp_size_in_bytes)
    return Footprint(parameters=tree_bytes(params), cache=tree_bytes(state),
                     temporaries=int(analysis.temp_size_in_bytes), total=int(total),
                     capacity=int(state.kv.valid.shape[-1]))


def fit_budget(state_for: Callable[[int], object], footprint_of: Callable[[object], Footprint], lowest: int,
               limit: int, fixed_bytes: int) -> tuple[int, Footprint, int]:
    """(the largest budget B >= ``lowest`` whose step fits ``limit``, its footprint, compiles); B = lowest - 1
    (and the lowest's footprint) when even ``lowest`` does not fit.

    ``state_for(B)``: the state's ShapeDtypeStructs for a budget of B tokens per layer (cheap); ``footprint_of``
    compiles. ``fixed_bytes``: what every footprint holds besides the state and temporaries (parameters, frame),
    a lower bound that with the state's exact bytes rules budgets out without compiling.
    """
    by_capacity: dict[int, Footprint] = {}

    def capacity(b: int) -> int:
        return int(state_for(b).kv.valid.shape[-1])

    def measured(b: int) -> Footprint:
        state = state_for(b)
        c = int(state.kv.valid.shape[-1])
        if c not in by_capacity:
            by_capacity[c] = footprint_of(state)
        return by_capacity[c]

    def predicted(b: int, temps: Callable[[int], float]) -> float:
        c = capacity(b)
        return fixed_bytes + tree_bytes(state_for(b)) + temps(c) if c not in by_capacity else by_capacity[c].total

    low = measured(lowest)
    if low.total > limit:
        return lowest - 1, low, len(by_capacity)
    lo, hi = lowest, _first_over(lambda b: fixed_bytes + tree_bytes(state_for(b)) > limit, lowest)
    while hi - lo > 1:
        temps = _interpolated_temporaries(by_capacity)
        guess = _last_under(lambda b: predicted(b, temps) <= limit, lo, hi)
        guess = min(max(guess, lo + 1), hi - 1)
        if measured(guess).total <= limit:
            lo = guess
        else:
            hi = guess
    return lo, measured(lo), len(by_capacity)


def _interpolated_temporaries(by_capacity: dict[int, Footprint]) -> Callable[[int], float]:
    """Temporaries at a capacity: linear between the measured capacities around it, flat beyond them."""
    points = sorted((c, f.temporaries) for c, f in by_capacity.items())

    def at(c: int) -> float:
        below = [p for p in points if p[0] <= c] or points[:1]
        above = [p for p in points if p[0] >= c] or points[-1:]
        (c0, t0), (c1, t1) = below[-1], above[0]
        return t0 if c1 == c0 else t0 + (t1 - t0) * (c - c0) / (c1 - c0)

    return at


def _first_over(over: Callable[[int], bool], start: int) -> int:
    """The smallest b > start with ``over(b)``, for a monotone ``over`` false at ``start``: doubling steps, then
    bisection."""
    lo, step = start, 1
    while not over(lo + step):
        lo, step = lo + step, 2 * step
    return _last_under(lambda b: not over(b), lo, lo + step) + 1


def _last_under(ok: Callable[[int], bool], lo: int, hi: int) -> int:
    """The largest b in [lo, hi) with ``ok(b)`` for a monotone ``ok`` (True, then False), or lo."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def protected_tokens(tokens_per_frame: int, window: int) -> int:
    """The smallest budget a policy accepts: frame 0 and ``window`` recent frames (``stream.init_state``)."""
    return tokens_per_frame * (1 + window)


def refusal(limit: int, where: str, lowest: int, footprint: Footprint, dtype: str, size: int) -> RunError:
    """Why not even the protected tokens fit, and what would: bf16 halves the parameters and the cache, a
    smaller --size shrinks every frame."""
    hints = []
    if dtype != "bfloat16":
        estimate = footprint.total - (footprint.parameters + footprint.cache) // 2
        hints.append(f"--dtype bfloat16 (about {gib(estimate)})")
    hints.append(f"a smaller --size (now {size})")
    return RunError(f"option --memory: {gib(limit)} ({where}) cannot hold even the hard-protected budget of "
                    f"{lowest} tokens per layer (frame 0 and the window): its step needs {gib(footprint.total)} "
                    f"(parameters {gib(footprint.parameters)}, cache {gib(footprint.cache)}, temporaries "
                    f"{gib(footprint.temporaries)}); try {' or '.join(hints)}, or a larger --memory")


def fit_run_budget(plan_for: Callable[[str], object], step_fn, params, frame, limit: int, where: str, lowest: int,
                   dtype: str, size: int) -> tuple[object, MemoryPlan]:
    """(the run's CachePlan for the largest budget that fits, its MemoryPlan); ``plan_for("Ntok")`` makes the
    run's plan for a budget, ``step_fn`` is the step the run compiles. RunError when nothing fits."""
    import jax

    states: dict[int, object] = {}

    def state_for(b: int):
        if b not in states:
            states[b] = jax.eval_shape(plan_for(f"{b}tok").make_state)
        return states[b]

    fixed = tree_bytes(params) + tree_bytes(frame)
    tokens, footprint, compiles = fit_budget(state_for, lambda state: step_footprint(step_fn, params, state, frame),
                                             lowest, limit, fixed)
    if tokens < lowest:
        raise refusal(limit, where, lowest, footprint, dtype, size)
    return plan_for(f"{tokens}tok"), MemoryPlan(limit, where, tokens, footprint, compiles)
