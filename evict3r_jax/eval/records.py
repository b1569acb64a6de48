"""The per-sequence log of an evaluation, ``OUT/sequences.jsonl``: what is finished is never lost.

The runner (:mod:`evict3r_jax.eval.runner`) appends one line as soon as a sequence's every method (the
full-cache baseline and each ``<policy>@<budget>``) is done, flushed and fsynced; the tables are then built from
this file. A rerun of the same command skips the sequences already in it; one whose options that decide the
metrics differ from the recorded ones is refused, naming each difference. ``merge`` builds one table from the
files of several ``--shard I/N`` runs.

Lines are JSON objects of two kinds:

``{"kind": "plan", "task": ..., "options": {...}, "groups": [...], "shard": [I, N], ...}``
    written when a run starts: what it evaluates (groups and their sequences, in order) and how;
``{"kind": "sequence", "task": ..., "group": ..., "sequence": ..., "options": {...}, "methods": {...}}``
    one sequence's per-method results (see ``runner.evaluate_job``).

A line cut short by a kill is dropped (with a warning) before anything is appended.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Iterable

from evict3r_jax.io.writers import to_jsonable

logger = logging.getLogger(__name__)

SEQUENCES_FILE = "sequences.jsonl"


class RecordsError(ValueError):
    """A sequences.jsonl that does not fit the command (other options, another plan, missing sequences)."""


def job_key(task: str, group_label: str, sequence: str) -> str:
    """The identity of one sequence of one task: ``video-depth/sintel/alley_2``."""
    return f"{task}/{group_label}/{sequence}"


def record_key(record: dict) -> str:
    return job_key(record["task"], record["group"], record["sequence"])


def dumps(record: dict) -> str:
    """One line of the log (floats as their shortest exact repr: a record reads back bit-identical)."""
    return json.dumps(record, default=to_jsonable, allow_nan=True, separators=(",", ":"))


def log_path(out_dir: str | os.PathLike) -> Path:
    return Path(out_dir).expanduser() / SEQUENCES_FILE


def read_log(path: str | os.PathLike) -> list[dict]:
    """Every complete line of a log, in order; a torn last line (a killed writer) is skipped with a warning."""
    path = Path(path)
    if not path.exists():
        return []
    lines = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            lines.append(json.loads(line))
        except json.JSONDecodeError:
            logger.warning("%s line %d is incomplete (a writer was killed mid-line): ignored", path, number)
    return lines


def repair(path: Path) -> None:
    """Cut a torn last line off, so the next append starts on a line of its own."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        logger.warning("%s: dropping an incomplete last line (%d bytes)", path, len(data) - keep)
        with open(path, "r+b") as handle:
            handle.truncate(keep)


def append(path: Path, record: dict) -> None:
    """Append one record as a line, on disk before this returns."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(dumps(record) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def sequences_of(lines: Iterable[dict], task: str) -> dict[str, dict]:
    """The sequence records of a task by job key (a later line of the same sequence wins)."""
    return {record_key(line): line for line in lines if line.get("kind") == "sequence" and line["task"] == task}


def plans_of(lines: Iterable[dict], task: str) -> list[dict]:
    return [line for line in lines if line.get("kind") == "plan" and line["task"] == task]


def option_differences(saved: dict, given: dict) -> list[str]:
    """'policy: saved 'evict3r', given 'h2o'' for every option that differs."""
    return [f"{name}: saved {saved.get(name)!r}, given {given.get(name)!r}"
            for name in sorted(set(saved) | set(given)) if saved.get(name) != given.get(name)]


def check_options(records: dict[str, dict], options: dict, where: Path) -> None:
    """Refuse a run whose options differ from those of the sequences already recorded in ``where``."""
    for record in records.values():
        differences = option_differences(record["options"], options)
        if differences:
            raise RecordsError(
                f"{where} holds {len(records)} sequence(s) of {record['task']} evaluated with other options ("
                + "; ".join(differences) + "): rerun with the recorded options to continue it, or choose another "
                "--out")
