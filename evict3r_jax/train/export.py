"""Turn a training run's last checkpoint into shipped weights: ``params.npz`` plus ``info.json`` with the run's
options, its length and time, and the metrics measured here on the example and on held-out seeds.

    python -m evict3r_jax.train.export runs/small --name small_scenes --command "evict3r-jax train ..."
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import jax
import orbax.checkpoint as ocp

from evict3r_jax import config, model, pretrained
from evict3r_jax.train import evaluate, trainer


def run_options(run: Path) -> trainer.TrainOptions:
    saved = json.loads((run / "options.json").read_text())
    saved["size"] = tuple(saved["size"])
    saved["freeze"] = tuple(saved["freeze"])
    for field in ("span", "corr_layers", "corr_heads"):   # tuples, saved as JSON lists
        if saved.get(field) is not None:
            saved[field] = tuple(saved[field])
    return trainer.TrainOptions(**saved)


def last_params(run: Path) -> tuple[trainer.TrainOptions, dict, int]:
    """(options, params as numpy, step) of the run's latest checkpoint."""
    opts = run_options(run)
    cfg = config.preset(opts.preset)
    abstract_params = model.abstract_params(cfg)
    optimizer = trainer.make_optimizer(opts, abstract_params)
    abstract = {"params": abstract_params, "opt_state": jax.eval_shape(optimizer.init, abstract_params)}
    with ocp.CheckpointManager(run.absolute() / "checkpoints") as manager:
        step = manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"{run} has no checkpoint")
        restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    return opts, jax.tree_util.tree_map(lambda x: jax.device_get(x), restored["params"]), step


def training_seconds(run: Path) -> float | None:
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return lines[-1]["elapsed_s"] if lines else None


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.export", description=__doc__)
    p.add_argument("run", type=Path)
    p.add_argument("--name", default=pretrained.DEFAULT_NAME)
    p.add_argument("--command", default="", help="the training command, recorded in info.json")
    p.add_argument("--held-out", type=int, default=8)
    args = p.parse_args(argv)
    opts, params, step = last_params(args.run)
    cfg = config.preset(opts.preset)
    folder = pretrained.WEIGHTS_DIR / args.name
    pretrained.save_params_npz(folder / pretrained.PARAMS_FILE, params)
    random_params = model.init_params(cfg, seed=0)
    metrics = {
        "example_16_frames": evaluate.evaluate_example(params, cfg, opts.size, 16),
        "held_out": evaluate.evaluate_held_out(params, cfg, opts.size, 16, args.held_out),
        "random_weights_example_16_frames": evaluate.evaluate_example(random_params, cfg, opts.size, 16),
        "random_weights_held_out": evaluate.evaluate_held_out(random_params, cfg, opts.size, 16,
                                                              args.held_out)["mean"],
    }
    info = {"preset": opts.preset, "size": list(opts.size), "trained_on": pretrained.TRAINED_ON,
            "steps": step, "options": opts.to_json(), "command": args.command,
            "training_seconds": training_seconds(args.run), "parameters": model.count_params(params),
            "metrics": metrics}
    (folder / pretrained.INFO_FILE).write_text(json.dumps(info, indent=1))
    print(json.dumps({k: v for k, v in info.items() if k != "options"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
