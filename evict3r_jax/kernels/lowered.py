"""What the Pallas kernels become for an accelerator, read on any host from the lowered program.

``jax.jit(f).trace(...).lower(lowering_platforms=("cuda",))`` (or ``("tpu",)``) needs no device; the kernel sits
in it as a custom call whose body is serialized MLIR: Triton IR for ``cuda``, Mosaic for ``tpu``. These helpers
parse those bodies back to text and read off what decides speed and fit on the device:

  ``triton_loops``   each ``scf.for`` of a Triton body: its ``tt.dot`` ops at the loop's top level, dots under an
                     ``scf.if`` anywhere, and whether the upper bound is read from memory (a traced tile count);
  ``mosaic_vmem``    the VMEM the block shapes (``window_bounds``) and scratch imply: each block padded to whole
                     (sublane x 128 lane) tiles, two buffers unless its ``pipeline_mode`` asks for one.

    python -m evict3r_jax.kernels.lowered      # the flash kernel at streamvggt_1b's 518x392 shapes

These parse through jax's bundled MLIR bindings (``jax._src``): a check of what this jax version emits.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import re

import numpy as np

DEFAULT_SCOPED_VMEM = 16 * 2**20   # the default scoped VMEM limit of TPU v4, v5e and v5p
TPU_HBM_BYTES = 95 * 2**30         # v5p's HBM, the largest of those: a cache budget no TPU of them can exceed


def _custom_calls(lowered):
    calls = []

    def walk(op):
        for region in op.regions:
            for block in region.blocks:
                for inner in block.operations:
                    if inner.operation.name == "stablehlo.custom_call":
                        calls.append(inner.operation)
                    walk(inner.operation)

    walk(lowered.compiler_ir("stablehlo").operation)
    return calls


def kernel_bodies(lowered) -> list[str]:
    """The MLIR text of every Triton or Mosaic kernel in ``lowered`` (a ``jax.stages.Lowered``)."""
    from jax._src.interpreters import mlir
    from jax._src.lib.mlir import ir

    bodies = []
    for op in _custom_calls(lowered):
        target = ir.StringAttr(op.attributes["call_target_name"]).value
        if target == "__gpu$xla.gpu.triton":
            data = ir.StringAttr(op.attributes["mhlo.backend_config"]["ir"]).value_bytes
            with _triton_context():
                bodies.append(str(ir.Module.parse(data)))
        elif target == "tpu_custom_call":
            from jax._src.lib import tpu
            from jaxlib.mlir.passmanager import PassManager

            config = json.loads(ir.StringAttr(op.attributes["backend_config"]).value)
            data = base64.b64decode(config["custom_call_config"]["body"])
            ctx = mlir.make_ir_context()
            tpu.register_dialect(ctx)
            with ctx:
                ctx.allow_unregistered_dialects = True   # the versioned "stable_mosaic" form, read back below
                module = ir.Module.parse(data)
                PassManager.parse("builtin.module(mosaic-serde{serialize=false})").run(module.operation)
                bodies.append(str(module))
    return bodies


@dataclasses.dataclass(frozen=True)
class Loop:
    depth: int               # scf.for nesting depth (1: a loop of the kernel body)
    dots: int                # tt.dot ops directly in the loop body (not under a nested region)
    bound_from_load: bool    # the upper bound is a value loaded from memory (e.g. a tile count)


def _triton_context():
    from jax._src.interpreters import mlir
    from jax._src.lib.triton import dialect as tt_dialect

    ctx = mlir.JaxIrContext()
    ctx.append_dialect_registry(mlir.upstream_dialects)
    tt_dialect.register_dialect(ctx)
    ctx.load_all_available_dialects()
    return ctx


def _from_load(value, hops: int = 0) -> bool:
    """Whether ``value`` is (arith ops of) a ``tt.load``: read from memory, not a constant."""
    from jax._src.lib.mlir import ir

    owner = value.owner
    if not isinstance(owner, ir.Operation) and hasattr(owner, "operation"):
        owner = owner.operation
    if not isinstance(owner, ir.Operation):
        return False                                   # a block argument
    if owner.name == "tt.load":
        return True
    if hops > 8 or not owner.name.startswith("arith."):
        return False
    return any(_from_load(operand, hops + 1) for operand in owner.operands)


def triton_loops(text: str) -> tuple[list[Loop], int]:
    """(the scf.for loops of a Triton body in program order, the number of tt.dot ops under any scf.if)."""
    from jax._src.lib.mlir import ir

    loops, under_if = [], 0

    def walk(op, ancestors):
        nonlocal under_if
        name = op.name
        if name == "tt.dot":
            if any(kind == "scf.if" for kind, _ in ancestors):
                under_if += 1
            if ancestors and ancestors[-1][0] == "scf.for":
                i = ancestors[-1][1]
                loops[i] = dataclasses.replace(loops[i], dots=loops[i].dots + 1)
        here = None
        if name == "scf.for":
            depth = 1 + sum(a[0] == "scf.for" for a in ancestors)
            loops.append(Loop(depth, 0, _from_load(op.operands[1])))
            here = ("scf.for", len(loops) - 1)
        elif name in ("scf.if", "scf.while"):
            here = (name, -1)
        inner = ancestors + [here] if here else ancestors
        for region in op.regions:
            for block in region.blocks:
                for child in block.operations:
                    walk(child.operation, inner)

    with _triton_context():
        module = ir.Module.parse(text)
        walk(module.operation, [])
    return loops, under_if


_MEMREF = re.compile(r"memref<([\dx]+)x(\w+), #tpu\.memory_space<(\w+)>>")
_BYTES = {"f32": 4, "i32": 4, "bf16": 2, "f16": 2, "i16": 2, "i8": 1, "i1": 4}


def _padded_bytes(shape: list[int], dtype: str) -> int:
    """A VMEM block's bytes: the last dim in whole 128-lane tiles, the one before in whole sublane tiles
    (8 rows of 32-bit, 16 of 16-bit, 32 of 8-bit)."""
    itemsize = _BYTES[dtype]
    dims = list(shape)
    dims[-1] = -(-dims[-1] // 128) * 128
    if len(dims) >= 2:
        rows = 8 * 4 // itemsize
        dims[-2] = -(-dims[-2] // rows) * rows
    return math.prod(dims) * itemsize


@dataclasses.dataclass(frozen=True)
class Vmem:
    blocks: int          # bytes of the pipelined blocks, buffers included
    scratch: int         # bytes of the VMEM scratch
    smem: int            # bytes of the scalar-prefetched operands (SMEM)
    windows: tuple       # (window_bounds, dtype, buffers) of each block

    @property
    def total(self) -> int:
        return self.blocks + self.scratch


def mosaic_vmem(text: str) -> Vmem:
    """The VMEM a Mosaic kernel's blocks and scratch take (Mosaic's own internal scratch not counted)."""
    head = next(line for line in text.splitlines() if "window_params" in line)
    params = head[head.index("(") + 1:head.index(") attributes")]
    memrefs = _MEMREF.findall(params)
    prefetch = int(re.search(r"scalar_prefetch = (\d+)", head).group(1))
    scratch = int(re.search(r"scratch_operands = (\d+)", head).group(1))
    windows = re.findall(r"\{(pipeline_mode = [^,]+, )?transform_indices = @\w+, window_bounds = "
                         r"array<i64: ([\d, ]+)>\}", head)
    window_refs = memrefs[prefetch:len(memrefs) - scratch]
    if len(window_refs) != len(windows):
        raise ValueError(f"{len(windows)} window params for {len(window_refs)} block operands")
    blocks, described = 0, []
    for (mode, bounds), (_, dtype, _space) in zip(windows, window_refs):
        shape = [int(b) for b in bounds.split(",")]
        buffers = 1 if "synchronous" in mode else 2
        blocks += buffers * _padded_bytes(shape, dtype)
        described.append((tuple(shape), dtype, buffers))
    scratch_bytes = sum(_padded_bytes([int(s) for s in shape.split("x")], dtype)
                        for shape, dtype, space in memrefs[len(memrefs) - scratch:] if space == "vmem")
    smem = sum(int(np.prod([int(s) for s in shape.split("x")])) * _BYTES[dtype]
               for shape, dtype, _ in memrefs[:prefetch])
    return Vmem(blocks, scratch_bytes, smem, tuple(described))


def lower_flash(q_shape, capacity: int, dtype, platform: str, with_key_totals: bool = True):
    """The flash kernel on q [h, m, d] over ``capacity`` keys, lowered for ``platform`` ("cuda" or "tpu")."""
    import jax
    import jax.numpy as jnp

    from evict3r_jax.kernels import flash_attention as fa

    h, m, d = q_shape
    target = "tpu" if platform == "tpu" else "gpu"

    def call(q, k, v, allowed):
        return fa._flash_attention(q, k, v, allowed, None, with_key_totals, None, None, False, target, None, None)

    kv = jax.ShapeDtypeStruct((h, capacity, d), dtype)
    return jax.jit(call).trace(jax.ShapeDtypeStruct(q_shape, dtype), kv, kv,
                               jax.ShapeDtypeStruct((capacity,), jnp.bool_)).lower(lowering_platforms=(platform,))


def largest_capacity(cfg, image_hw, dtype) -> int:
    """The cache capacity per layer the planner gives a budget of a whole v5p's HBM (``TPU_HBM_BYTES``)."""
    from evict3r_jax import budgets

    return budgets.plan_cache(cfg, image_hw, budgets.Budget.bytes(TPU_HBM_BYTES), dtype=dtype).capacity


def cuda_loops(q_shape, capacity: int, dtype, with_key_totals: bool = True) -> tuple[list[Loop], int]:
    """``triton_loops`` of the flash kernel's Triton body at these shapes."""
    (body,) = kernel_bodies(lower_flash(q_shape, capacity, dtype, "cuda", with_key_totals))
    return triton_loops(body)


def tpu_vmem(q_shape, capacity: int, dtype, with_key_totals: bool = True) -> Vmem:
    """``mosaic_vmem`` of the flash kernel's Mosaic body at these shapes."""
    (body,) = kernel_bodies(lower_flash(q_shape, capacity, dtype, "tpu", with_key_totals))
    return mosaic_vmem(body)


def main() -> int:
    import jax.numpy as jnp

    from evict3r_jax import config
    from evict3r_jax.kernels import flash_attention as fa

    cfg = config.streamvggt_1b()
    hw = (392, 518)
    q_shape = (cfg.num_heads, cfg.tokens_per_frame(*hw), cfg.embed_dim // cfg.num_heads)
    print(f"flash kernel at streamvggt_1b, 518x392: q {q_shape}")
    for dtype in (jnp.bfloat16, jnp.float32):
        name = jnp.dtype(dtype).name
        loops, under_if = cuda_loops(q_shape, 8192, dtype)
        print(f"cuda, {name}, 8192 keys: loops (depth, top-level tt.dot, bound loaded) "
              f"{[(lp.depth, lp.dots, lp.bound_from_load) for lp in loops]}, tt.dot under scf.if: {under_if}")
        for capacity in (2048, 14336, 16384, largest_capacity(cfg, hw, dtype)):
            vmem = tpu_vmem(q_shape, capacity, dtype)
            print(f"tpu, {name}, {capacity} keys: VMEM {vmem.total / 2**20:.2f} MiB (blocks "
                  f"{vmem.blocks / 2**10:.0f} KiB, scratch {vmem.scratch / 2**10:.0f} KiB), SMEM "
                  f"{vmem.smem / 2**10:.1f} KiB")
        for target in ("gpu", "tpu"):
            cost = fa.call_cost(q_shape, 8192, dtype, True, target=target)
            print(f"{target}, {name}, 8192 keys, every tile listed, with the statistic: "
                  f"{cost.flops / 1e9:.2f} GFLOP, {cost.bytes_accessed / 2**20:.1f} MiB moved "
                  f"({cost.flops / cost.bytes_accessed:.0f} FLOP/byte)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
