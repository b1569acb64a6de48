"""Resume points: the whole stream state saved every K frames, so a killed run continues where it was.

    OUT/resume/frame_00000120/state/        the StreamState pytree (orbax): KV cache, eviction scores and
                                            settings, camera cache, frame index, PRNG key
    OUT/resume/frame_00000120/resume.json   the run's options, input and model identity, and its progress: the
                                            frames written (names, source positions), stats totals, timings

A point is built in a hidden staging folder and renamed into place, so every ``frame_*`` folder is complete; a
process killed while saving leaves only a staging folder, which the next save or resume removes. The frames a
point counts are on disk before it is saved (the writer is flushed first).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from evict3r_jax.runner.options import RunError, RunOptions, option_flag
from weights_convert.checkpoint import CheckpointDamaged, check_manifest, damage_message, is_damage, write_manifest

RESUME_DIR, STATE_DIR, RECORD_FILE = "resume", "state", "resume.json"
POINT_PREFIX, STAGING_PREFIX = "frame_", ".staging-"
FORMAT_VERSION = 1


def resume_dir(out_dir: Path) -> Path:
    return out_dir / RESUME_DIR


def _points(out_dir: Path) -> list[Path]:
    folder = resume_dir(out_dir)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.name.startswith(POINT_PREFIX) and (p / RECORD_FILE).is_file())


def latest_point(out_dir: Path) -> Path | None:
    points = _points(out_dir)
    return points[-1] if points else None


def save_point(out_dir: Path, state, record: dict) -> Path:
    """Save ``state`` and ``record`` as the point of ``record["frames_done"]``; older points are removed after."""
    import orbax.checkpoint as ocp

    folder = resume_dir(out_dir).absolute()  # orbax wants absolute paths
    folder.mkdir(parents=True, exist_ok=True)
    _remove_staging(folder)
    destination = folder / f"{POINT_PREFIX}{record['frames_done']:08d}"
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=folder))
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            checkpointer.save(staging / STATE_DIR, state)
        write_manifest(staging / STATE_DIR)
        (staging / RECORD_FILE).write_text(json.dumps({"version": FORMAT_VERSION, **record}, indent=1))
        if destination.exists():
            shutil.rmtree(destination)
        os.replace(staging, destination)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for older in _points(out_dir):
        if older.name != destination.name:
            shutil.rmtree(older, ignore_errors=True)
    return destination


def _remove_staging(folder: Path) -> None:
    for path in folder.glob(f"{STAGING_PREFIX}*"):
        shutil.rmtree(path, ignore_errors=True)


def read_record(point: Path) -> dict:
    try:
        record = json.loads((point / RECORD_FILE).read_text())
    except (OSError, ValueError) as error:
        raise RunError(f"resume point {point} is damaged: {RECORD_FILE} is unreadable ({error})") from None
    if record.get("version") != FORMAT_VERSION:
        raise RunError(f"resume point {point} has format {record.get('version')}, this version reads "
                       f"{FORMAT_VERSION}")
    return record


def load_state(point: Path, abstract_state):
    """The saved state, restored onto the shapes, dtypes and device of ``abstract_state``."""
    import jax
    import orbax.checkpoint as ocp

    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device),
                                    abstract_state)
    try:
        check_manifest(point / STATE_DIR, what="resume point")
    except CheckpointDamaged as error:
        raise RunError(f"{error}; an older point is gone, so start again (--overwrite)") from None
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            return checkpointer.restore((point / STATE_DIR).absolute(), target)
    except Exception as error:  # orbax reports a shape or tree mismatch with many types
        if is_damage(error):
            raise RunError(damage_message("resume point", point, error)) from error
        raise RunError(f"resume point {point} does not match this run's state ({type(error).__name__}: "
                       f"{error})") from error


def remove_points(out_dir: Path) -> None:
    """A finished run needs no resume point (they can be as large as the cache)."""
    shutil.rmtree(resume_dir(out_dir), ignore_errors=True)


def option_differences(saved: RunOptions, given: dict) -> list[str]:
    """'--budget: saved 0.3, given 0.5' for every results option given with another value than the saved one."""
    saved_values = saved.results_options()
    unknown = sorted(set(given) - set(saved.as_dict()))
    if unknown:
        raise TypeError(f"unknown run options: {', '.join(unknown)}")
    return [f"{option_flag(name)}: saved {saved_values[name]!r}, given {value!r}"
            for name, value in sorted(given.items()) if name in saved_values and value != saved_values[name]]


def identity_differences(saved: dict, now: dict, what: str) -> list[str]:
    """'input files: saved 12, now 13' for every entry of an identity (input or model) that changed."""
    return [f"{what} {key}: saved {saved.get(key)!r}, now {now.get(key)!r}"
            for key in sorted(set(saved) | set(now)) if saved.get(key) != now.get(key)]
