"""One-process against two-process evaluation of the same fake data, in one run: wall time of each and whether the
tables agree (every metric, every sequence; latencies are not compared).

    python -m evict3r_jax.benchmarks.eval_scale                     # pose on fake Sintel, 4 sequences, random tiny weights
    python -m evict3r_jax.benchmarks.eval_scale --sequences 6 --preset small

Both runs are subprocesses (``evict3r-jax eval ... [--distributed]``), so each pays its own start and compile as a
user's would; the two-process run has a coordinator on a free port of 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def metric_view(results: dict) -> dict:
    """Per group and method: the sequences, the averages and counts (what the tables say, timings aside)."""
    return {f"{group['label']}/{method}": [group["sequences"], entry.get("average"), entry["evaluated"],
                                           entry["skipped"]]
            for group in results["groups"] for method, entry in group["methods"].items()}


def _eval_argv(out: Path, sequences: int, preset: str) -> list[str]:
    weights = ["--random-weights", "--preset", preset] if preset != "small" else []
    return [sys.executable, "-m", "evict3r_jax.cli", "eval", "pose", "--fake-data", "--datasets", "sintel",
            "--max-sequences", str(sequences), "--budgets", "0.5", "--log-level", "warning", "--out", str(out),
            *weights]


def run(sequences: int = 4, preset: str = "tiny", workdir: str | None = None) -> dict:
    root = Path(workdir or tempfile.mkdtemp(prefix="eval_scale_"))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    start = time.perf_counter()
    subprocess.run(_eval_argv(root / "one", sequences, preset), check=True, env=env, capture_output=True)
    one_s = time.perf_counter() - start
    port = _free_port()
    start = time.perf_counter()
    processes = [subprocess.Popen(_eval_argv(root / "two", sequences, preset) + [
        "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for process in processes:
        _, err = process.communicate(timeout=1800)
        if process.returncode != 0:
            raise RuntimeError(f"a distributed process failed: {err[-2000:]}")
    two_s = time.perf_counter() - start
    one, two = (json.loads((root / name / "pose.json").read_text()) for name in ("one", "two"))
    return {"sequences": sequences, "preset": preset, "one_process_s": round(one_s, 1),
            "two_processes_s": round(two_s, 1), "ratio_one_over_two": round(one_s / two_s, 2),
            "tables_equal": metric_view(one) == metric_view(two), "cpus": os.cpu_count()}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evict3r_jax.benchmarks.eval_scale",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--sequences", type=int, default=4, help="fake Sintel sequences (default 4)")
    parser.add_argument("--preset", default="tiny", help="tiny (random weights, default) or small (shipped)")
    parser.add_argument("--workdir", default=None, help="where the two evaluations write (default a temp folder)")
    args = parser.parse_args(argv)
    result = run(args.sequences, args.preset, args.workdir)
    print(f"| one process | two processes | one / two | tables equal |\n|---|---|---|---|\n"
          f"| {result['one_process_s']} s | {result['two_processes_s']} s | {result['ratio_one_over_two']} | "
          f"{result['tables_equal']} |")
    print(json.dumps(result))
    return 0 if result["tables_equal"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
