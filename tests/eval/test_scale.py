"""Evaluation that survives a kill and spreads over processes: OUT/sequences.jsonl, --shard I/N with
``eval merge``, and --distributed on two CPU processes of jax.distributed (coordinator on 127.0.0.1).

Every variant must give the tables of one uninterrupted process: the same sequences, the same metric values
(latencies differ run to run and are not compared).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evict3r_jax.benchmarks.eval_scale import metric_view
from evict3r_jax.eval import distributed, records, runner

# Random tiny weights: the plumbing is under test, not the scores; 3 sequences so that shares differ in size.
COMMON = ["pose", "--fake-data", "--datasets", "sintel", "--max-sequences", "3", "--budgets", "0.5",
          "--random-weights", "--log-level", "warning"]
ROOT = Path(__file__).resolve().parents[2]


def read_results(out: Path) -> dict:
    return json.loads((out / "pose.json").read_text())


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    assert runner.main([*COMMON, "--out", str(out)]) == 0
    return out


def sequence_lines(out: Path) -> list[dict]:
    return [line for line in records.read_log(records.log_path(out)) if line.get("kind") == "sequence"]


def test_every_sequence_is_logged_as_it_finishes(uninterrupted):
    lines = sequence_lines(uninterrupted)
    assert len(lines) == 3 and len({records.record_key(line) for line in lines}) == 3
    assert all(line["options"]["policy"] == "evict3r" and line["options"]["budgets"] == ["0.5"] for line in lines)


def test_a_killed_eval_continues_from_its_log_to_the_same_tables(uninterrupted, tmp_path, caplog):
    """What a SIGKILL after the first sequence leaves (the plan, one record, a torn line) is continued."""
    out = tmp_path / "killed"
    out.mkdir()
    log = records.log_path(uninterrupted).read_text().splitlines(keepends=True)
    plan = next(line for line in log if json.loads(line)["kind"] == "plan")
    first = next(line for line in log if json.loads(line)["kind"] == "sequence")
    second = next(line for line in log if json.loads(line)["kind"] == "sequence" and line != first)
    (out / records.SEQUENCES_FILE).write_text(plan + first + second[: len(second) // 2])   # killed mid-line
    assert runner.main([*COMMON, "--out", str(out)]) == 0
    assert "incomplete last line" in caplog.text
    assert len(sequence_lines(out)) == 3   # the two missing, streamed now; the first not again
    assert metric_view(read_results(out)) == metric_view(read_results(uninterrupted))


def test_an_eval_killed_with_sigkill_continues_to_the_same_tables(uninterrupted, tmp_path):
    """A real SIGKILL once the first sequence is in the log; the rerun streams only the rest."""
    out = tmp_path / "sigkill"
    argv = [sys.executable, "-m", "evict3r_jax.cli", "eval", *COMMON, "--out", str(out)]
    process = subprocess.Popen(argv, env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT)),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        if records.log_path(out).exists() and sequence_lines(out):
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    kept = len(sequence_lines(out))
    assert 1 <= kept <= 3
    assert runner.main([*COMMON, "--out", str(out)]) == 0
    lines = sequence_lines(out)
    assert len({records.record_key(line) for line in lines}) == 3 and len(lines) == 3   # none streamed twice
    assert metric_view(read_results(out)) == metric_view(read_results(uninterrupted))


def test_a_rerun_with_other_options_is_refused(uninterrupted, tmp_path, capsys):
    out = tmp_path / "other"
    out.mkdir()
    (out / records.SEQUENCES_FILE).write_text(records.log_path(uninterrupted).read_text())
    argv = [*COMMON, "--out", str(out)]
    argv[argv.index("0.5")] = "0.3"
    assert runner.main(argv) == 2
    err = capsys.readouterr().err
    assert "budgets: saved ['0.5'], given ['0.3']" in err and "Traceback" not in err


def test_shards_merged_give_the_one_process_tables(uninterrupted, tmp_path, capsys):
    shards = [tmp_path / f"shard{i}" for i in range(2)]
    for i, out in enumerate(shards):
        assert runner.main([*COMMON, "--out", str(out), "--shard", f"{i}/2"]) == 0
    counts = [len(sequence_lines(out)) for out in shards]
    assert sorted(counts) == [1, 2]   # balanced by frames: the 3 sequences split 2 + 1
    merged = tmp_path / "merged"
    assert runner.main(["merge", *map(str, shards), "--out", str(merged)]) == 0
    assert metric_view(read_results(merged)) == metric_view(read_results(uninterrupted))
    # a shard missing is named, not averaged over
    assert runner.main(["merge", str(shards[0]), "--out", str(tmp_path / "half")]) == 2
    assert "finish those shards first" in capsys.readouterr().err


def test_split_is_deterministic_and_balanced_by_frames():
    assert distributed.split_jobs([10, 1, 1, 8], 2) == [[0], [1, 2, 3]]
    assert distributed.split_jobs([5, 5, 5], 3) == [[0], [1], [2]]
    assert distributed.split_jobs([3], 2) == [[0], []]
    assert distributed.parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "-1/2", "x/2", "1"):
        with pytest.raises(ValueError):
            distributed.parse_shard(bad)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_process(index: int, out: Path, port: int, extra=()) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    argv = [sys.executable, "-m", "evict3r_jax.cli", "eval", *COMMON, "--out", str(out), "--distributed",
            "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(index), *extra]
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_distributed_processes_give_the_one_process_tables(uninterrupted, tmp_path):
    out = tmp_path / "distributed"
    port = free_port()
    processes = [start_process(i, out, port) for i in range(2)]
    outputs = [p.communicate(timeout=600) for p in processes]
    for p, (stdout, stderr) in zip(processes, outputs):
        assert p.returncode == 0, stderr
    assert "its sequences went to process 0" in outputs[1][1]
    assert len(sequence_lines(out)) == 3   # process 0 wrote the other's records, delivered through the runtime
    assert metric_view(read_results(out)) == metric_view(read_results(uninterrupted))


@pytest.mark.slow  # two processes and a heartbeat timeout: minutes on 2 cores; run with -m slow
def test_a_dead_process_stops_the_others_with_a_clear_error(tmp_path):
    """Process 1 is killed once it has joined; process 0 names it after the heartbeat timeout instead of
    waiting for its sequences forever."""
    out = tmp_path / "dead"
    port = free_port()
    lead = start_process(0, out, port, ["--heartbeat-timeout", "5"])
    peer = start_process(1, out, port, ["--heartbeat-timeout", "5", "--log-level", "info"])
    deadline = time.monotonic() + 300
    for line in peer.stderr:   # "process 1 of 2 (jax.distributed)": it has joined the runtime
        if "process 1 of 2" in line or time.monotonic() > deadline:
            break
    peer.send_signal(signal.SIGKILL)
    peer.wait()
    _, stderr = lead.communicate(timeout=300)   # it streams its own share first, then finds the peer dead
    assert lead.returncode not in (0, None), stderr
    assert "process 1 of 2" in stderr and ("heartbeats" in stderr or "undelivered" in stderr), stderr
    assert "Traceback" not in stderr, stderr
