"""An evaluation spread over processes and hosts on JAX's own runtime (``jax.distributed``), or over job-array
shards that never talk to each other.

    evict3r-jax eval pose --data ROOT --out OUT --distributed                       # SLURM / Open MPI / TPU pods
    evict3r-jax eval pose --data ROOT --out OUT --distributed --coordinator HOST:PORT --num-processes 2 --process-id 0
    evict3r-jax eval pose --data ROOT --out OUT_I --shard I/N                       # one job-array task
    evict3r-jax eval merge OUT_0 OUT_1 ... --out OUT                                # the shards' one table

The sequences of every (dataset, density) group are split over the processes by :func:`split_jobs`
(deterministic, balanced by frame count); each process streams its share on its local devices. In a
distributed run the processes hand their per-sequence records to process 0 through the runtime's key-value store
(no shared disk needed); process 0 appends them to ``OUT/sequences.jsonl`` as they arrive and writes the tables.

A process that dies: the runtime's heartbeats notice it within ``heartbeat_timeout`` seconds. Process 0 then
stops with an error naming the process and the sequences it did not deliver (what arrived is in
``sequences.jsonl``; rerunning the same command finishes the rest). When process 0 dies, the runtime ends
the other processes itself ("Terminating process because the JAX distributed service detected fatal errors").
"""

from __future__ import annotations

import heapq
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from evict3r_jax.eval import datasets as ds

logger = logging.getLogger(__name__)

KEY_PREFIX = "evict3r_eval"
DEFAULT_HEARTBEAT_TIMEOUT_S = 60
POLL_MS = 1000


class DistributedError(RuntimeError):
    """Another process failed or died; the message says which and what was not delivered."""


# ----------------------------------------------------------------------------------------------------
# Splitting the work
# ----------------------------------------------------------------------------------------------------


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise ValueError(f"option --shard: {text!r} is not I/N (e.g. 0/4)") from None
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"option --shard: {text!r} needs 0 <= I < N")
    return index, count


def frame_count(task: str, dataset: str, density: str | None, root: Path, sequence: str) -> int:
    """How many frames a sequence streams, from its file listing alone (the work it is worth)."""
    root = Path(root)
    if task == "recon":
        if dataset == "7scenes":
            total = sum(1 for path in (root / sequence).iterdir() if "color" in path.name)
            return len(range(total)[::ds.RECON_KEYFRAME_STRIDES[dataset][density]])
        total = len(list((root / sequence / "images").iterdir()))
        return len(ds.nrgbd_frame_indices(total, ds.RECON_KEYFRAME_STRIDES[dataset][density]))
    folder = {"sintel": root / "training" / "final" / sequence,
              "kitti": root / ds.KITTI_SUBDIR / "image_gathered" / sequence,
              "tum": root / sequence / "rgb_90"}[dataset]
    return sum(1 for path in folder.iterdir() if path.suffix.lower() == ".png")


def split_jobs(weights: Sequence[int], count: int) -> list[list[int]]:
    """Job indices per process: heaviest job first to the least loaded process (ties: the lower job index,
    the lower process), each share in job order. Deterministic: every process computes the same split."""
    shares: list[list[int]] = [[] for _ in range(count)]
    loads = [(0, process) for process in range(count)]
    heapq.heapify(loads)
    for job in sorted(range(len(weights)), key=lambda job: (-weights[job], job)):
        load, process = heapq.heappop(loads)
        shares[process].append(job)
        heapq.heappush(loads, (load + weights[job], process))
    return [sorted(share) for share in shares]


# ----------------------------------------------------------------------------------------------------
# The runtime
# ----------------------------------------------------------------------------------------------------


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               heartbeat_timeout_s: int = DEFAULT_HEARTBEAT_TIMEOUT_S) -> "Runtime":
    """``jax.distributed.initialize`` (auto-detected on SLURM, Open MPI and TPU pods when no coordinator is
    given) in the runtime's recoverable mode, so that process 0 outlives a dead peer and reports it."""
    import jax
    from jax._src import distributed as jax_distributed

    jax.config.update("jax_enable_recoverability", True)
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
                               initialization_timeout=max(60, heartbeat_timeout_s),
                               heartbeat_timeout_seconds=heartbeat_timeout_s)
    return Runtime(jax_distributed.global_state.client, jax.process_index(), jax.process_count())


@dataclass
class Runtime:
    """The processes of a distributed evaluation and the key-value store they share (the runtime's client)."""

    client: object
    index: int
    count: int

    def _key(self, *parts: str) -> str:
        return "/".join((KEY_PREFIX, *parts))

    def broadcast(self, name: str, value: dict | None = None) -> dict:
        """Process 0 sets ``value``; every other process waits for it (and gets it back)."""
        if self.index == 0:
            self.client.key_value_set(self._key("broadcast", name), json.dumps(value))
            return value
        return json.loads(self._wait(self._key("broadcast", name), [0], f"process 0's {name}"))

    def publish(self, job: str, record_text: str) -> None:
        self.client.key_value_set(self._key("job", job), record_text)

    def publish_error(self, message: str) -> None:
        self.client.key_value_set(self._key("error", str(self.index)), message)

    def arrived(self) -> dict[str, str]:
        """Every job record published so far: {job key: record text}."""
        prefix = self._key("job") + "/"
        return {key[len(prefix):]: value for key, value in self.client.key_value_dir_get(prefix)}

    def _errors(self) -> dict[int, str]:
        prefix = self._key("error") + "/"
        return {int(key[len(prefix):]): value for key, value in self.client.key_value_dir_get(prefix)}

    def _dead(self, processes: Sequence[int]) -> list[int]:
        live = self.client.get_live_nodes(list(range(self.count)))
        return [process for process in processes if process not in live]

    def _wait(self, key: str, senders: Sequence[int], what: str) -> str:
        while True:
            try:
                return self.client.blocking_key_value_get(key, POLL_MS)
            except Exception as error:  # noqa: BLE001 - the runtime's timeout: look at the peers, wait on
                if "DEADLINE_EXCEEDED" not in str(error):
                    raise
            self._check_peers(senders, what)

    def _failures(self, processes: Sequence[int]) -> dict[int, str]:
        """Why each of ``processes`` can no longer deliver: its own error message, or its missing heartbeats."""
        errors = self._errors()
        failures = {process: f"failed: {errors[process]}" for process in processes if process in errors}
        for process in self._dead(processes):
            failures.setdefault(process, "stopped sending heartbeats (died or was killed)")
        return failures

    def _check_peers(self, senders: Sequence[int], what: str) -> None:
        failures = self._failures(senders)
        if failures:
            raise DistributedError("; ".join(f"process {process} of {self.count} {reason}"
                                             for process, reason in sorted(failures.items()))
                                   + f", before delivering {what}")

    def wait_for_jobs(self, jobs_by_process: dict[int, list[str]], on_record) -> None:
        """Process 0: hand every awaited job's record to ``on_record(job, text)`` as it arrives; raise
        :class:`DistributedError` when a sender failed or died with jobs undelivered."""
        pending = {process: set(jobs) for process, jobs in jobs_by_process.items() if jobs}
        while pending:
            # Failures first, deliveries second: a process that delivered its last job and left is no failure.
            failures = self._failures(list(pending))
            for job, text in self.arrived().items():
                for process, jobs in list(pending.items()):
                    if job in jobs:
                        on_record(job, text)
                        jobs.discard(job)
                        if not jobs:
                            del pending[process]
            failed = {process: reason for process, reason in failures.items() if process in pending}
            if failed:
                raise DistributedError("; ".join(
                    f"process {process} of {self.count} {reason}, {len(pending[process])} sequence(s) undelivered "
                    f"({', '.join(sorted(pending[process])[:4])}{' ...' if len(pending[process]) > 4 else ''})"
                    for process, reason in sorted(failed.items())))
            if pending:
                time.sleep(POLL_MS / 1e3)

    def shutdown(self) -> None:
        import jax

        jax.distributed.shutdown()
