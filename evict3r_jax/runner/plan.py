"""The first two steps of a run, before any weights are loaded: open the input, and plan the cache.

Both only read headers and shapes (``jax.eval_shape``), so every mistake in the input or the options is reported
before a long run starts or any memory is allocated.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any


from evict3r_jax import config as config_lib
from evict3r_jax import io as eio
from evict3r_jax.trees import tree_bytes
from evict3r_jax.runner.options import RunError, RunOptions, policy_for


@dataclass(frozen=True)
class OpenedInput:
    """A checked frame source: every header read, the stream's length counted when it can be."""

    source: eio.FrameSource
    original_size: tuple[int, int]     # (width, height) of the source frames
    n_frames: int | None               # frames the run will stream (None: a video that does not say)
    image_size: tuple[int, int]        # (width, height) the model sees

    def fingerprint(self) -> dict:
        """What identifies the input (for a resume): where it is and a digest of its files' names and sizes."""
        digest = hashlib.sha256()
        for path in self.source.paths:
            stat = path.stat()
            digest.update(f"{path.name}|{stat.st_size}\n".encode())
        return {"path": str(Path(self.source.description).expanduser().resolve()), "kind": self.source.kind,
                "files": len(self.source.paths), "digest": digest.hexdigest()[:16]}


def open_input(input: str | os.PathLike, options: RunOptions) -> OpenedInput:
    """Resolve ``input``, check every frame's header and count the frames."""
    source = eio.list_frames(input)
    original_size = eio.check_frame_sizes(source)
    n_frames = eio.count_frames(source, stride=options.stride, max_frames=options.max_frames)
    image_size = eio.output_size(*original_size, mode=options.mode, target=options.size)
    return OpenedInput(source, original_size, n_frames, image_size)


@dataclass(frozen=True)
class CachePlan:
    """How the stream's state is made: the policy, its budget and the capacities, checked against memory."""

    cfg: config_lib.ModelConfig
    policy: str
    budget: Any                        # a budgets.Budget, or None for policy "none"
    capacity_frames: int | None
    options: RunOptions
    image_size: tuple[int, int]
    n_frames: int | None
    memory: Any = None                 # the runner.memory.MemoryPlan of --memory / --budget auto, else None

    def make_state(self, capacity_tokens: int | None = None, camera_capacity_frames: int | None = None):
        """A fresh, empty stream state (call under ``jax.eval_shape`` for its shapes only); ``capacity_tokens`` and
        ``camera_capacity_frames``: larger static capacities than the plan's (members of one stacked program
        share the largest; unused slots are masked, so the outputs stay the same)."""
        import jax.numpy as jnp

        from evict3r_jax import stream

        o = self.options
        width, height = self.image_size
        return stream.init_state(self.cfg, (height, width), self.capacity_frames, policy=self.policy,
                                 budget=self.budget, temp=o.temp, window=o.window, headroom=o.headroom,
                                 horizon_frames=self.n_frames,
                                 camera_capacity_frames=camera_capacity_frames or o.camera_capacity_frames,
                                 dtype=jnp.bfloat16 if o.dtype == "bfloat16" else jnp.float32,
                                 **({} if capacity_tokens is None else {"capacity_tokens": capacity_tokens}))


def _budget(policy: str, budget, n_frames: int | None):
    from evict3r_jax.budgets import Budget
    from evict3r_jax.eviction import POLICIES

    if policy not in POLICIES:
        raise RunError(f"option --policy {policy}: choose one of {', '.join(sorted(POLICIES))}")
    if policy == "none":
        if budget is not None:
            raise RunError(f"option --budget {budget}: policy 'none' keeps every token, so it takes no budget "
                           "(leave --policy out for the default evict3r)")
        return None
    if budget is None:
        raise RunError(f"option --policy {policy}: needs --budget (e.g. 0.3, 4000tok or 512MB)")
    try:
        return Budget.parse(str(budget), horizon_frames=n_frames)
    except ValueError as error:
        raise RunError(f"option --budget {budget}: {error}") from error


def _capacity_frames(policy: str, capacity_frames: int | None, opened: OpenedInput) -> int | None:
    n_frames = opened.n_frames
    if policy != "none":
        return capacity_frames
    if capacity_frames is None:
        if n_frames is None:
            raise RunError(f"video {opened.source.description} does not say how many frames it has: pass "
                           "--max-frames or --capacity-frames to size the cache")
        return n_frames
    if n_frames is not None and capacity_frames < n_frames:
        raise RunError(f"option --capacity-frames {capacity_frames}: the stream has {n_frames} frames and policy "
                       f"'none' evicts nothing, so the cache must hold all of them (--capacity-frames {n_frames}, "
                       f"--max-frames {capacity_frames}, or an eviction --policy with a --budget)")
    return capacity_frames


def plan_cache(opened: OpenedInput, options: RunOptions, cfg: config_lib.ModelConfig):
    """(CachePlan, the state's ShapeDtypeStructs); RunError naming the option when the cache cannot be made or
    would not fit the device's memory beside the weights."""
    import jax

    from evict3r_jax import model as model_lib

    from evict3r_jax.runner.options import AUTO_BUDGET

    if options.budget == AUTO_BUDGET:
        plan = fitted_plan(opened, options, cfg)
        return plan, jax.eval_shape(plan.make_state)
    policy = policy_for(options.policy, options.budget)
    budget = _budget(policy, options.budget, opened.n_frames)
    capacity_frames = _capacity_frames(policy, options.capacity_frames, opened)
    if policy.startswith("evict3r_official") and opened.n_frames is None:
        raise RunError(f"option --policy {policy}: the official procedure needs the stream's length; pass "
                       "--max-frames")
    plan = CachePlan(cfg, policy, budget, capacity_frames, options, opened.image_size, opened.n_frames)
    try:
        abstract_state = jax.eval_shape(plan.make_state)
    except ValueError as error:
        culprit = f"--budget {options.budget}" if policy != "none" else f"--capacity-frames {capacity_frames}"
        raise RunError(f"option {culprit}: {error}") from error
    needed, weights = tree_bytes(abstract_state), tree_bytes(model_lib.abstract_params(cfg))
    limit, where = memory_limit(jax.devices()[0])
    if limit is not None and needed + weights > limit:
        raise RunError(f"option --capacity-frames {capacity_frames}: the cache needs {gib(needed)} "
                       f"(plus {gib(weights)} of weights), more than the {gib(limit)} {where}")
    return plan, abstract_state


def fitted_plan(opened: OpenedInput, options: RunOptions, cfg: config_lib.ModelConfig) -> CachePlan:
    """The plan of the largest eviction budget whose compiled step fits ``options.memory`` (default: the device's
    free memory less a margin), with its ``runner.memory.MemoryPlan``; its options name that budget in tokens, so
    a resume repeats it exactly."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from evict3r_jax import model as model_lib
    from evict3r_jax.runner import memory
    from evict3r_jax.runner.pipeline import jitted_step

    policy = policy_for(options.policy, options.budget)
    if options.memory is not None:
        limit, where = memory.parse_memory(options.memory), f"--memory {options.memory}"
    else:
        limit, where = memory.auto_limit(jax.devices()[0])

    def plan_for(budget: str) -> CachePlan:
        resolved = dataclasses.replace(options, budget=budget, memory=None)
        return CachePlan(cfg, policy, _budget(policy, budget, opened.n_frames), None, resolved, opened.image_size,
                         opened.n_frames)

    params = model_lib.abstract_params(cfg)
    if options.dtype == "bfloat16":
        params = jax.eval_shape(lambda p: model_lib.cast_params(p, jnp.bfloat16), params)
    width, height = opened.image_size
    frame = jax.ShapeDtypeStruct((height, width, 3), jnp.float32)
    lowest = memory.protected_tokens(cfg.tokens_per_frame(height, width), options.window)
    plan, memory_plan = memory.fit_run_budget(plan_for, jitted_step(cfg, options.camera_mode, policy), params,
                                              frame, limit, where, lowest, options.dtype, options.size)
    return dataclasses.replace(plan, memory=memory_plan)


def memory_limit(device) -> tuple[int | None, str]:
    """(bytes the device can hold or None, a description)."""
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"memory of {device}"
    if device.platform == "cpu":
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "physical memory of this machine"
        except (ValueError, OSError, AttributeError):
            pass
    return None, str(device)


def cache_bytes_by_part(state) -> dict[str, int]:
    """Bytes of a stream state (or its ShapeDtypeStructs) by part, plus the total of every leaf."""
    from evict3r_jax import cache

    if hasattr(cache, "cache_bytes") and not _is_abstract(state):
        parts = {key: int(value) for key, value in cache.cache_bytes(state).items()}
    else:
        kv = state.kv
        parts = {"kv_keys_values": tree_bytes([kv.k, kv.v]),
                 "kv_metadata": tree_bytes([kv.valid, kv.frame_id, kv.token_id]),
                 "camera_cache": tree_bytes(state.camera)}
    total = tree_bytes(state)
    other = total - sum(parts.values())
    if other > 0:
        parts["other"] = other
    parts["total"] = total
    return parts


def _is_abstract(tree) -> bool:
    import jax

    return any(isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree_util.tree_leaves(tree))


def gib(n: int) -> str:
    return f"{n / 2**30:.2f} GiB"


def describe_cache(plan: CachePlan, abstract_state) -> str:
    """One phrase for the log: what bounds the cache (a budget under a policy, or a capacity in frames)."""
    total = gib(tree_bytes(abstract_state))
    if plan.policy == "none":
        return f"full cache of {plan.capacity_frames} frames, {total}"
    return (f"policy {plan.policy}, budget {plan.options.budget}, {int(abstract_state.kv.valid.shape[-1])} tokens "
            f"per layer, {total}")
