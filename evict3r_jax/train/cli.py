"""``evict3r-jax train``: train (or fine-tune) a preset on generated scenes; rerun the same command to resume.

    evict3r-jax train --preset small --steps 6000 --out runs/small
    evict3r-jax train --preset streamvggt_1b --init ckpt/streamvggt_1b --freeze encoder --size 518,392 ...
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Sequence

from evict3r_jax.runner.options import number_type
from evict3r_jax.train import trainer

COUNT, STEPS = number_type(int, minimum=1), number_type(int, minimum=0)
WEIGHT = number_type(float, minimum=0)


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size takes WIDTH,HEIGHT (got {text!r})") from None
    return width, height


def pair(kind):
    """An argparse type for ``A,B`` of ``kind``."""
    def parse(text):
        try:
            a, b = (kind(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected A,B (got {text!r})") from None
        return a, b
    return parse


def ints(text: str) -> tuple[int, ...]:
    """An argparse type for comma-separated integers."""
    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers (got {text!r})") from None


def _span(text: str) -> tuple[float, float]:
    low, high = pair(float)(text)
    if not 0 < low <= high <= 1:
        raise argparse.ArgumentTypeError(f"needs 0 < MIN <= MAX <= 1 (got {text!r})")
    return low, high


def build_parser() -> argparse.ArgumentParser:
    d = trainer.TrainOptions()
    p = argparse.ArgumentParser(prog="evict3r-jax train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=d.preset, help="model preset (default %(default)s)")
    p.add_argument("--init", default=None, help="start from this .npz or converted checkpoint directory")
    p.add_argument("--out", default=d.out, help="run directory: checkpoints/, metrics.jsonl (default %(default)s)")
    p.add_argument("--steps", type=COUNT, default=d.steps)
    p.add_argument("--batch", type=COUNT, default=d.batch, help="sequences per step")
    p.add_argument("--frames", type=COUNT, default=d.frames, help="frames per sequence")
    p.add_argument("--size", type=_size, default=d.size, help="WIDTH,HEIGHT, multiples of 14 (default 112,84)")
    p.add_argument("--span", type=_span, default=d.span,
                   help="MIN,MAX part of the camera path per clip, drawn log-uniformly (default: 0.2 to 0.6 uniform)")
    p.add_argument("--lr", type=number_type(float, above=0), default=d.lr, help="peak learning rate")
    p.add_argument("--min-lr-ratio", type=number_type(float, minimum=0, maximum=1), default=d.min_lr_ratio)
    p.add_argument("--warmup", type=STEPS, default=d.warmup, help="linear warmup steps")
    p.add_argument("--weight-decay", type=WEIGHT, default=d.weight_decay)
    p.add_argument("--clip-norm", type=number_type(float, above=0), default=d.clip_norm, help="global gradient-norm clip")
    p.add_argument("--scale-anchor", type=WEIGHT, default=d.scale_anchor,
                   help="weight of the scale anchor on predicted depth/points (0 = upstream's loss exactly)")
    p.add_argument("--no-fit", action="store_true",
                   help="regress the normalised targets directly instead of upstream's scale-and-shift fit")
    p.add_argument("--camera-weight", type=WEIGHT, default=d.camera_weight,
                   help="weight of the camera loss term (default %(default)s, upstream's)")
    p.add_argument("--corr-weight", type=WEIGHT, default=d.corr_weight,
                   help="weight of the correspondence loss on the global attention (train.correspondence; "
                        "default 0: none)")
    p.add_argument("--corr-layers", type=ints, default=None,
                   help="global layers it supervises, comma-separated (default the middle one)")
    p.add_argument("--corr-heads", type=ints, default=None, help="heads it supervises (default all)")
    p.add_argument("--freeze", default="", help=f"comma-separated groups {sorted(trainer.FREEZE_GROUPS)} "
                                                "or params-tree prefixes that get no update")
    p.add_argument("--seed", type=int, default=d.seed, help="init and data seed")
    p.add_argument("--checkpoint-every", type=COUNT, default=d.checkpoint_every)
    p.add_argument("--log-every", type=COUNT, default=d.log_every)
    p.add_argument("--stop-at", type=COUNT, default=None,
                   help="end this invocation after that step, with a checkpoint (rerun to go on)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    opts = trainer.TrainOptions(
        preset=args.preset, init=args.init, steps=args.steps, batch=args.batch, frames=args.frames,
        size=args.size, span=args.span, lr=args.lr, min_lr_ratio=args.min_lr_ratio, warmup=args.warmup,
        weight_decay=args.weight_decay, clip_norm=args.clip_norm, scale_anchor=args.scale_anchor, fit=not args.no_fit,
        camera_weight=args.camera_weight, corr_weight=args.corr_weight, corr_layers=args.corr_layers,
        corr_heads=args.corr_heads,
        freeze=tuple(f for f in args.freeze.split(",") if f), seed=args.seed, out=args.out,
        checkpoint_every=args.checkpoint_every, log_every=args.log_every, progress=not args.no_progress,
        stop_at=args.stop_at)
    try:
        result = trainer.train(opts)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"done: step {result['step']} of {opts.steps}, last loss {result['metrics'].get('loss', float('nan')):.4f}, "
          f"checkpoints in {opts.out}/checkpoints")
    return 0


if __name__ == "__main__":
    sys.exit(main())
