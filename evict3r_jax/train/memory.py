"""The memory a train step needs, from XLA's compiled memory analysis: nothing is allocated, so the 1.26B-parameter
``streamvggt_1b`` step can be sized on a machine that could not hold it.

    python -m evict3r_jax.train.memory --preset streamvggt_1b --batch 1 --frames 4 --size 518,392
    python -m evict3r_jax.train.memory --preset streamvggt_1b --batch 1 --frames 4 --size 518,392 --freeze encoder

The step is compiled for the default backend (``JAX_PLATFORMS=cpu`` or ``cuda`` picks one); the figures are that
backend's buffer assignment (``trainer.step_memory``). Params, optimizer state and batch are the arguments
(float32); params and optimizer state are donated, so the updated ones reuse their buffers; temporaries are
the activations kept for the backward pass, the gradients and the update's scratch.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Sequence

import jax

from evict3r_jax.train import trainer

GIB = 2**30


def _size(n: int) -> str:
    return f"{n / GIB:.2f} GiB" if n >= GIB / 4 else f"{n / 2**20:.1f} MiB"


def measure(opts: trainer.TrainOptions) -> dict:
    started = time.time()
    stats = trainer.step_memory(opts)
    return {**stats, "compile_seconds": round(time.time() - started, 1), "backend": jax.default_backend(),
            "preset": opts.preset, "batch": opts.batch, "frames": opts.frames, "size": list(opts.size),
            "freeze": list(opts.freeze)}


def report(m: dict) -> str:
    rows = [("parameters", f"{m['parameters']:,} ({m['trainable_parameters']:,} trained)"),
            ("params", _size(m['params_bytes'])),
            ("optimizer state (AdamW moments of the trained params)", _size(m['opt_state_bytes'])),
            ("batch", _size(m['batch_bytes'])),
            ("temporaries (activations, gradients, update scratch)", _size(m['temp_bytes'])),
            ("outputs not aliased to a donated argument", _size((m['output_bytes'] - m['alias_bytes']))),
            ("peak (arguments + outputs - aliased + temporaries)", _size(m['peak_bytes']))]
    head = (f"{m['preset']}, batch {m['batch']} x {m['frames']} frames at {m['size'][0]}x{m['size'][1]}, "
            f"freeze {','.join(m['freeze']) or 'nothing'} ({m['backend']}, compiled in {m['compile_seconds']} s)")
    return head + "\n" + "\n".join(f"  {name}: {value}" for name, value in rows)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.memory", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="streamvggt_1b")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--size", default="518,392", help="WIDTH,HEIGHT, multiples of 14")
    p.add_argument("--freeze", default="", help=f"as for train: {sorted(trainer.FREEZE_GROUPS)} or prefixes")
    p.add_argument("--no-fit", action="store_true", help="as for train: direct regression, no scale-and-shift fit")
    p.add_argument("--json", default=None, help="also write the figures to this file")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.split(","))
    opts = trainer.TrainOptions(preset=args.preset, batch=args.batch, frames=args.frames, size=(width, height),
                                freeze=tuple(f for f in args.freeze.split(",") if f), fit=not args.no_fit)
    m = measure(opts)
    print(report(m))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(m, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
