"""Resume: a run killed with SIGKILL mid-stream continues from its last resume point, and every file it writes
equals an uninterrupted run's; a resume with other options or another input is refused, listing the
differences, and leaves the output folder as it was.

The killed run is a subprocess that SIGKILLs itself when the step is called for frame KILL_AT (no cleanup,
no finally: what a crash or the OOM killer leaves behind). The shipped weights (preset small, the default without
--checkpoint), 56x42 frames, evict3r at a budget that evicts from frame 3 on, so the saved state carries real
eviction scores.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from evict3r_jax import cli
from evict3r_jax import io as eio
from evict3r_jax.runner import resume

N, EVERY, KILL_AT = 9, 3, 7          # points after frames 3 and 6; killed while frame 7 is being computed
RUN = ["run", "--example", "--example-frames", str(N), "--size", "56", "--budget", "40tok", "--quiet",
       "--no-compilation-cache"]

KILLER = textwrap.dedent("""
    import os, signal, sys
    from evict3r_jax import cli
    from evict3r_jax.runner import pipeline

    real = pipeline.jitted_step

    def killing(cfg, camera_mode="upstream", policy="none"):
        step = real(cfg, camera_mode, policy)

        def step_or_die(params, state, frame):
            if int(state.step) == {kill_at}:
                os.kill(os.getpid(), signal.SIGKILL)
            return step(params, state, frame)

        return step_or_die

    pipeline.jitted_step = killing
    sys.exit(cli.main(sys.argv[1:]))
""")


def files_of(out: Path) -> dict[str, Path]:
    return {str(p.relative_to(out)): p for p in sorted(out.rglob("*"))
            if p.is_file() and p.parts[len(out.parts)] in ("frames", "depth")}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    assert cli.main([*RUN, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    out = tmp_path_factory.mktemp("killed") / "out"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run([sys.executable, "-c", KILLER.format(kill_at=KILL_AT), *RUN,
                             "--checkpoint-every", str(EVERY), "--out", str(out)],
                            capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == -signal.SIGKILL, result.stderr
    return out


def test_a_killed_run_keeps_its_last_resume_point(killed):
    point = resume.latest_point(killed)
    assert point is not None and point.name == "frame_00000006"
    assert [p.name for p in resume.resume_dir(killed).iterdir()] == ["frame_00000006"]   # older points removed
    record = resume.read_record(point)
    assert record["frames_done"] == 6 and record["next_source_index"] == 6
    assert record["options"]["budget"] == "40tok" and record["options"]["policy"] is None
    summary = eio.read_json(killed / "summary.json")
    assert summary["completed"] is False and summary["status"] == "running"   # SIGKILL: no final summary


@pytest.mark.parametrize("argv, needles", [
    (["--budget", "50tok", "--policy", "h2o"], ["--budget: saved '40tok', given '50tok'",
                                                "--policy: saved None, given 'h2o'"]),
    (["--size", "112", "--seed", "3"], ["--seed: saved 0, given 3", "--size: saved 56, given 112"]),
    (["elsewhere/"], ["input: saved"]),
    (["--random-weights"], ["--random-weights: saved False, given True"]),
])
def test_a_resume_with_other_options_is_refused_listing_them(killed, capsys, argv, needles):
    before = {name: path.read_bytes() for name, path in files_of(killed).items()}
    summary_before = (killed / "summary.json").read_bytes()
    code = cli.main(["run", "--resume", str(killed), *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"--resume {killed}" in err and "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    after = files_of(killed)
    assert {name: path.read_bytes() for name, path in after.items()} == before   # nothing written or lost
    assert (killed / "summary.json").read_bytes() == summary_before
    assert resume.latest_point(killed) is not None


def data_files(folder: Path) -> list[Path]:
    """The orbax/TensorStore data files of a saved state, largest first (not its manifests or metadata)."""
    files = [p for p in folder.rglob("*") if p.is_file() and not p.name.endswith(".json")
             and "metadata" not in p.name]
    return sorted(files, key=lambda p: -p.stat().st_size)


@pytest.mark.parametrize("damage", [pytest.param("removed", marks=pytest.mark.slow), "truncated"])  # a process each
def test_a_damaged_resume_point_says_so_in_one_line(killed, tmp_path, damage):
    """In a fresh process, so that what orbax's and TensorStore's threads print at exit is seen too."""
    copy = tmp_path / "out"
    shutil.copytree(killed, copy)
    victim = data_files(resume.latest_point(copy) / resume.STATE_DIR)[0]
    if damage == "removed":
        victim.unlink()
    else:
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    result = subprocess.run([sys.executable, "-m", "evict3r_jax.cli", "run", "--resume", str(copy)],
                            capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=600)
    assert result.returncode == 2, result.stderr
    assert "is damaged" in result.stderr and ("missing" if damage == "removed" else "truncated") in result.stderr
    assert "Traceback" not in result.stderr, result.stderr


def test_resume_gives_the_uninterrupted_results(killed, uninterrupted, capsys):
    code = cli.main(["run", "--resume", str(killed), "--budget", "40tok", "--quiet"])   # the saved value: fine
    out = capsys.readouterr().out
    assert code == 0 and "resumed at frame 6" in out, out
    expected, got = files_of(uninterrupted), files_of(killed)
    assert sorted(got) == sorted(expected) and len([n for n in got if n.endswith(".npz")]) == N
    for name, path in expected.items():
        if name.endswith(".npz"):
            a, b = eio.read_frame_npz(path), eio.read_frame_npz(got[name])
            assert a.keys() == b.keys(), name
            for key in a:
                np.testing.assert_array_equal(b[key], a[key], err_msg=f"{name} {key}")
        else:
            assert got[name].read_bytes() == path.read_bytes(), name
    for final in ("trajectory_tum.txt", "intrinsics.json", "points.ply"):
        assert (killed / final).read_bytes() == (uninterrupted / final).read_bytes(), final
    summary, reference = eio.read_json(killed / "summary.json"), eio.read_json(uninterrupted / "summary.json")
    assert summary["completed"] and summary["resumed"]["from_frame"] == 6
    for key in ("frames", "frame_names", "source_indices", "evicted_tokens_per_layer", "valid_tokens_per_layer",
                "overflow_frames_per_layer", "camera", "stats_last_frame", "pretrained", "example_metrics"):
        assert summary[key] == reference[key], key
    assert sum(summary["evicted_tokens_per_layer"]) > 0
    assert summary["pretrained"] == "small_scenes" and summary["example_metrics"]["frames"] == N
    assert len(summary["timing"]["latency_ms"]) == N
    assert not resume.resume_dir(killed).exists()            # a finished run needs no resume point
    code = cli.main(["run", "--resume", str(killed)])        # and resuming it says it is complete
    assert code == 2 and "that run is complete" in capsys.readouterr().err
    assert not [p for p in killed.rglob(".*") if p.is_file()]   # the killed writes' temporary files are gone


def test_resume_without_a_point_is_refused(tmp_path, capsys):
    code = cli.main(["run", "--resume", str(tmp_path)])
    assert code == 2 and "no resume point" in capsys.readouterr().err
