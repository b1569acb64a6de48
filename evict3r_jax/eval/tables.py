"""Paper-style tables of an evaluation run (:mod:`evict3r_jax.eval.runner`): Markdown, CSV and JSON.

For a task the runner writes, under its output folder (``<slug>`` = ``video_depth``, ``recon``, ``pose``):

``<slug>.md``
    the main table (rows: methods, i.e. "full cache" and ``<policy>@<budget>``; columns: each dataset's
    headline metrics (``dataset@density`` for reconstruction), KV-cache memory, per-frame latency and skipped
    sequences), then a per-dataset table of memory, latency, peak RSS and sequence counts;
``<slug>.csv``
    the main table with every metric of every dataset (medians and secondary metrics included), bytes
    rather than MiB;
``<slug>_per_dataset.csv``
    one row per (dataset, density, method): every metric, memory, latency and counts;
``<slug>.json``
    everything (per-sequence metrics, resolved budgets, per-frame latency statistics).

Memory in the tables is the KV cache (keys, values and per-slot metadata and scores; the camera-trunk cache,
identical for every method, is in the JSON): "alloc" is what the method's own cache plan allocates, "used"
the most slots it held at any moment (tokens held, the incoming frame included, times bytes per slot), both
as the maximum over sequences.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from evict3r_jax import io as eio

MIB = 2.0**20

# Headline metrics of each task's Markdown table: (key, header). The CSV carries every metric.
HEADLINE_METRICS = {
    "video-depth": (("abs_rel", "AbsRel↓"), ("delta_1.25", "δ<1.25↑")),
    "recon": (("acc", "Acc↓"), ("comp", "Comp↓"), ("nc", "NC↑")),
    "pose": (("ate", "ATE↓"), ("rpe_trans", "RPE-t↓"), ("rpe_rot", "RPE-r°↓")),
}

TASK_TITLES = {
    "video-depth": "Video depth (Abs Rel and δ<1.25, one L1 scale per sequence, pixel-weighted over sequences)",
    "recon": "3D reconstruction (Acc, Comp, NC; unweighted mean over sequences)",
    "pose": "Camera pose (ATE, RPE-trans, RPE-rot after Sim(3) alignment; unweighted mean over sequences)",
}


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
            return f"{value:.3e}"
        return f"{value:.{digits}f}"
    return str(value)


def _mib(value: float | None) -> str:
    return "–" if value is None else f"{value / MIB:.2f}"


def _markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _csv_text(headers: list[str], rows: list[list[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(headers)
    for row in rows:
        writer.writerow(["" if value is None else value for value in row])
    return buffer.getvalue()


def _write_text(path: Path, text: str) -> Path:
    with eio.atomic_output(path) as handle:
        handle.write(text.encode("utf-8"))
    return path


def _metric_keys(results: dict) -> list[str]:
    """Every metric key seen in any average, in first-seen order."""
    keys: list[str] = []
    for group in results["groups"]:
        for entry in group["methods"].values():
            for key in (entry["average"] or {}):
                if key not in keys:
                    keys.append(key)
    return keys


def main_table(results: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows of the Markdown main table."""
    task = results["task"]
    headline = HEADLINE_METRICS[task]
    headers = ["method"]
    for group in results["groups"]:
        headers += [f"{group['label']} {title}" for _, title in headline]
    headers += ["KV alloc MiB", "KV used MiB", "ms/frame", "skipped"]
    rows = []
    for method in results["methods"]:
        row = [method]
        for group in results["groups"]:
            average = group["methods"][method]["average"] or {}
            row += [_fmt(average.get(key)) for key, _ in headline]
        summary = results["summary"][method]
        row += [_mib(summary["kv_alloc_bytes"]), _mib(summary["kv_used_bytes"]),
                _fmt(summary["ms_per_frame"], 2), str(summary["skipped"])]
        rows.append(row)
    return headers, rows


def per_dataset_rows(results: dict) -> tuple[list[str], list[list[Any]]]:
    """Headers and rows (raw values) of the long per-dataset table."""
    metric_keys = _metric_keys(results)
    headers = ["task", "dataset", "density", "method", "policy", "budget", "sequences", "evaluated", "skipped",
               "clamped_budgets", "frames", *metric_keys, "kv_alloc_bytes", "kv_alloc_sweep_bytes", "kv_used_bytes",
               "peak_tokens_per_layer", "camera_cache_bytes", "ms_per_frame", "ms_per_frame_median", "timed_frames",
               "timing", "peak_rss_mib"]
    rows = []
    for group in results["groups"]:
        for method, entry in group["methods"].items():
            average = entry["average"] or {}
            memory, latency = entry["memory"], entry["latency"]
            rows.append([results["task"], group["dataset"], group["density"], method, entry["policy"],
                         entry["budget"], entry["sequences"], entry["evaluated"], entry["skipped"],
                         entry["clamped"], entry["frames"], *[average.get(key) for key in metric_keys],
                         memory["kv_alloc_bytes"], memory["kv_alloc_sweep_bytes"], memory["kv_used_bytes"],
                         memory["peak_tokens_per_layer"], memory["camera_cache_bytes"], latency["ms_per_frame"],
                         latency["ms_per_frame_median"], latency["timed_frames"], latency["timing"],
                         entry["peak_rss_mib"]])
    return headers, rows


def main_csv(results: dict) -> tuple[list[str], list[list[Any]]]:
    """The wide main table: rows methods, columns ``<dataset>[@density]/<metric>`` for every metric."""
    metric_keys = _metric_keys(results)
    headers = ["method"]
    for group in results["groups"]:
        headers += [f"{group['label']}/{key}" for key in metric_keys]
    headers += ["kv_alloc_bytes", "kv_used_bytes", "ms_per_frame", "skipped"]
    rows = []
    for method in results["methods"]:
        row: list[Any] = [method]
        for group in results["groups"]:
            average = group["methods"][method]["average"] or {}
            row += [average.get(key) for key in metric_keys]
        summary = results["summary"][method]
        row += [summary["kv_alloc_bytes"], summary["kv_used_bytes"], summary["ms_per_frame"], summary["skipped"]]
        rows.append(row)
    return headers, rows


def markdown(results: dict) -> str:
    """The task's Markdown report: header lines, the main table, the per-dataset table, notes."""
    task = results["task"]
    model = results["model"]
    lines = [f"# {TASK_TITLES[task]}", ""]
    if model.get("random_weights"):
        lines += ["**RANDOM WEIGHTS (--random-weights): every number below is meaningless.**", ""]
    if model.get("checkpoint"):
        model_line = f"{model.get('config_name')} (checkpoint {model['checkpoint']})"
    elif model.get("random_weights"):
        model_line = f"{model.get('config_name')} (random init, seed {model.get('seed')})"
    elif model.get("pretrained"):
        model_line = (f"{model.get('config_name')} (the shipped weights {model['pretrained']}, trained on generated "
                      "scenes only, not the released checkpoint)")
    else:
        model_line = model.get("config_name") or "(not described: run_eval got no model_info)"
    lines += [
        f"- model: {model_line}",
        f"- policy: {results['policy']}, temp {results['temp']}, budgets {', '.join(results['budget_labels']) or '–'}"
        + (" (a plain number is a fraction P of each sequence's full cache: P x T frames x tokens per frame)"
           if any(budget["kind"] == "fraction" for budget in results["budgets"]) else ""),
        f"- data: {results['data_root']}; camera mode {results['camera_mode']}; device {results['device']}",
        "",
    ]
    headers, rows = main_table(results)
    lines += [_markdown_table(headers, rows), ""]
    detail_headers = ["dataset", "method", "sequences (evaluated / skipped)", "frames", "KV alloc MiB (own / sweep)",
                      "KV used MiB", "peak tokens/layer", "ms/frame (mean / median)", "peak RSS MiB"]
    detail_rows = []
    for group in results["groups"]:
        for method, entry in group["methods"].items():
            memory, latency = entry["memory"], entry["latency"]
            counts = f"{entry['sequences']} ({entry['evaluated']} / {entry['skipped']})"
            if entry["clamped"]:
                counts += f", {entry['clamped']} budget(s) raised to frame 0"
            detail_rows.append([
                group["label"], method, counts, str(entry["frames"]),
                f"{_mib(memory['kv_alloc_bytes'])} / {_mib(memory['kv_alloc_sweep_bytes'])}",
                _mib(memory["kv_used_bytes"]), _fmt(memory["peak_tokens_per_layer"]),
                f"{_fmt(latency['ms_per_frame'], 2)} / {_fmt(latency['ms_per_frame_median'], 2)}",
                _fmt(entry["peak_rss_mib"], 1)])
    lines += ["## Per dataset", "", _markdown_table(detail_headers, detail_rows), ""]
    timing_note = (
        "each budget streamed on its own (its own cache plan)" if results["timing"] == "separate" else
        "budget rows: one compiled step for all budgets together (sweep.make_sweep_step)")
    lines += [
        "Notes:",
        f"- ms/frame: wall time per streamed frame until its outputs are ready, the first (compiling) step of every "
        f"stream excluded; {timing_note}.",
        "- KV alloc: bytes the method's own cache plan allocates (\"sweep\": what the sweep allocates for it: the "
        "same in the members layout, the largest budget's capacity in the stacked one); KV used: the most slots "
        "held at once (incoming frame included) x bytes per slot; max over sequences.",
        "- skipped: sequences whose trajectory cannot be Sim(3)-aligned (DegenerateAlignmentError), skipped as "
        "upstream does; averages are over the rest.",
        "- a fractional budget below frame 0's tokens (which are never evicted) is raised to exactly frame 0; "
        "such sequences are counted in the per-dataset table.",
    ]
    return "\n".join(lines) + "\n"


def write_tables(results: dict, out_dir: str | Path) -> dict[str, str]:
    """Write the Markdown, both CSVs and the JSON of a run; returns {kind: path}."""
    out_dir = Path(out_dir)
    slug = results["task"].replace("-", "_")
    paths = {
        "markdown": out_dir / f"{slug}.md",
        "csv": out_dir / f"{slug}.csv",
        "per_dataset_csv": out_dir / f"{slug}_per_dataset.csv",
        "json": out_dir / f"{slug}.json",
    }
    results["files"] = {kind: str(path) for kind, path in paths.items()}
    _write_text(paths["markdown"], markdown(results))
    _write_text(paths["csv"], _csv_text(*main_csv(results)))
    _write_text(paths["per_dataset_csv"], _csv_text(*per_dataset_rows(results)))
    eio.write_json(paths["json"], results)
    return results["files"]
