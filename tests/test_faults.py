"""Faults a long job meets: nonsense numbers in the options, an output folder that holds an earlier run, a full
disk or a vanished output folder, a damaged checkpoint or resume point. Each is refused or reported in one line
naming the option or file, with the exit code ``evict3r-jax --help`` documents, never a traceback."""

from __future__ import annotations

import errno
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evict3r_jax import cli, example, runner
from evict3r_jax import io as eio
from evict3r_jax.runner.options import RunError, RunOptions, check_options

SIZE, N = 112, 4
FAST = ["--size", str(SIZE), "--no-compilation-cache", "--quiet", "--random-weights"]  # tiny: quick to compile


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    example.write_example(folder, N, runner.example_size(SIZE))
    return folder


# ----------------------------------------------------------------------------------------------------
# Numeric options: refused while parsing, the option named
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("option, value, needle", [
    ("--temp", "nan", "finite"), ("--temp", "-1", "> 0"), ("--temp", "0", "> 0"), ("--temp", "inf", "finite"),
    ("--window", "-3", ">= 0"), ("--window", "1.5", "integer"), ("--headroom", "0.5", ">= 1"),
    ("--headroom", "nan", "finite"), ("--conf-percentile", "150", "<= 100"), ("--conf-threshold", "nan", "finite"),
])
def test_run_refuses_nonsense_numbers_while_parsing(capsys, tmp_path, option, value, needle):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", str(tmp_path / "missing"), "--out", str(tmp_path / "out"), "--budget", "0.5",
                  option, value])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert f"argument {option}: " in err and needle in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("field, value, flag", [
    ("temp", math.nan, "--temp"), ("temp", -1.0, "--temp"), ("window", -3, "--window"),
    ("headroom", math.inf, "--headroom"), ("budget", "nantok", "--budget"), ("budget", "inftok", "--budget"),
    ("budget", "1.5", "--budget"), ("max_points", 0, "--max-points"),
])
def test_the_python_api_checks_the_same_numbers(field, value, flag):
    with pytest.raises(RunError, match=f"option {flag} "):
        check_options(RunOptions(**{field: value}))


@pytest.mark.parametrize("argv, needle", [
    (["--lr", "nan"], "argument --lr: must be a finite number"), (["--lr", "0"], "argument --lr: must be > 0"),
    (["--steps", "0"], "argument --steps: must be >= 1"), (["--steps", "-5"], "argument --steps: must be >= 1"),
    (["--min-lr-ratio", "2"], "argument --min-lr-ratio: must be <= 1"),
    (["--clip-norm", "inf"], "argument --clip-norm: must be a finite number"),
])
def test_train_refuses_nonsense_numbers(capsys, argv, needle):
    from evict3r_jax.train import cli as train_cli

    with pytest.raises(SystemExit) as exit_info:
        train_cli.build_parser().parse_args(argv)
    assert exit_info.value.code == 2 and needle in capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", [
    (["--temp", "nan"], "argument --temp: must be a finite number"),
    (["--max-sequences", "0"], "argument --max-sequences: must be >= 1"),
])
def test_eval_refuses_nonsense_numbers_while_parsing(capsys, tmp_path, argv, needle):
    from evict3r_jax.eval import runner as eval_runner

    with pytest.raises(SystemExit) as exit_info:
        eval_runner.main(["pose", "--fake-data", "--out", str(tmp_path / "e"), *argv])
    assert exit_info.value.code == 2 and needle in capsys.readouterr().err


@pytest.mark.parametrize("budgets, needle", [("nantok", "finite"), ("0.5,-1", "'-1'"), ("inftok", "finite")])
def test_eval_refuses_nonsense_budgets(capsys, tmp_path, budgets, needle):
    from evict3r_jax.eval import runner as eval_runner

    code = eval_runner.main(["pose", "--fake-data", "--out", str(tmp_path / "e"), "--budgets", budgets])
    err = capsys.readouterr().err
    assert code == 2 and "option --budgets" in err and needle in err


# ----------------------------------------------------------------------------------------------------
# The environment: a full disk, a vanished or read-only output folder -> exit 3, one line, frames kept
# ----------------------------------------------------------------------------------------------------


def _open_path(fd: int) -> str:
    return os.readlink(f"/proc/self/fd/{fd}")


@pytest.fixture
def disk_fills_at(monkeypatch):
    """``disk_fills_at(name, left)``: writes succeed until the first write of a file whose name holds ``name``;
    from then on only ``left`` bytes remain, and a write that does not fit fails with ENOSPC where a full disk
    does (the atomic writers fsync every file before renaming it)."""
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd to see which file is written")
    real_fsync = os.fsync

    def arm(name: str, left: int):
        space = {"left": None}

        def fsync(fd):
            size = os.fstat(fd).st_size
            if space["left"] is None and name in _open_path(fd):
                space["left"] = left
            if space["left"] is not None:
                if size > space["left"]:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                space["left"] -= size
            return real_fsync(fd)

        monkeypatch.setattr(os, "fsync", fsync)

    return arm


def check_frames_kept(out: Path, kept: int) -> dict:
    summary = eio.read_json(out / "summary.json")  # a complete file, either the first one or the last
    assert sorted(p.stem for p in (out / "frames").glob("*.npz")) == [f"frame_{i:04d}" for i in range(kept)]
    for i in range(kept):
        assert eio.read_frame_npz(out / "frames" / f"frame_{i:04d}.npz")["depth"].shape == (84, SIZE)
    assert not [p for p in out.rglob(".*") if p.is_file()], "a temporary file was left behind"
    return summary


def test_a_full_disk_exits_3_in_one_line_and_keeps_the_frames_before_it(capsys, tmp_path, frames, disk_fills_at):
    disk_fills_at("frame_0002.npz", 64_000)  # the small finals fit, a frame or the point cloud does not
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "run", frames, "--out", out, *FAST)
    assert code == cli.EXIT_ENVIRONMENT == 3
    assert "Traceback" not in err
    message = [line for line in err.splitlines() if line.startswith("evict3r-jax: error:")]
    assert message == [f"evict3r-jax: error: {out / 'frames' / 'frame_0002.npz'}: No space left on device "
                       "(free some space or choose another --out)"]
    assert (f"stopped at frame 2; the 2 frames before it and their trajectory and summary are in {out} "
            "(not written: point cloud)") in err
    summary = check_frames_kept(out, 2)
    assert summary["completed"] is False and summary["stopped_at"] == 2 and summary["frames"] == 2
    assert "No space left" in summary["error"] and any("points.ply" in e for e in summary["output_errors"])
    assert len(eio.read_tum(out / "trajectory_tum.txt")[0]) == 2 and not (out / "points.ply").exists()


def test_a_disk_too_full_for_the_summary_keeps_the_first_one_whole(capsys, tmp_path, frames, disk_fills_at):
    disk_fills_at("frame_0001.npz", 0)
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "run", frames, "--out", out, *FAST)
    assert code == 3 and "Traceback" not in err
    assert "the frame before it is in" in err and "not written: trajectory, point cloud and summary" in err
    summary = check_frames_kept(out, 1)
    assert summary["completed"] is False and summary["status"] == "running"  # the one written before frame 0


def test_an_output_folder_removed_mid_run_is_not_made_again(tmp_path, frames):
    out = tmp_path / "out"

    def remove_the_folder(k, *_):
        if k == 1:  # once frame 1 is on disk (its preview is written last), so that no write is under way
            deadline = time.monotonic() + 60
            while not (out / "depth" / "frame_0001.png").exists() and time.monotonic() < deadline:
                time.sleep(0.01)
            shutil.rmtree(out)

    with pytest.raises(OSError) as error:
        runner.run_stream_to_dir(frames, out, size=SIZE, progress=False, random_weights=True,
                                 on_frame=remove_the_folder)
    assert not out.exists()  # neither the frames after it nor the finals made a new, partial folder
    assert error.value.summary["completed"] is False and error.value.summary["outputs"] == {}
    assert cli._environment_problem(error.value) == f"{out / 'frames'}: the output folder was removed during the run"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a folder whatever its mode")
def test_a_read_only_output_folder_exits_3(capsys, tmp_path, frames):
    parent = tmp_path / "read_only"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        code, _, err = run_cli(capsys, "run", frames, "--out", parent / "out", *FAST)
    finally:
        parent.chmod(0o755)
    assert code == 3 and "Traceback" not in err
    assert f"{parent / 'out'}: Permission denied (choose a folder you can write)" in err


# ----------------------------------------------------------------------------------------------------
# Never lose an earlier run: a reused output folder is refused unless --overwrite (or --resume)
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory, frames) -> Path:
    """A finished run of 4 frames, with a file of the user's beside its outputs."""
    out = tmp_path_factory.mktemp("earlier") / "out"
    assert cli.main(["run", str(frames), "--out", str(out), *FAST]) == 0
    (out / "notes.txt").write_text("the user's own file")
    return out


def test_a_folder_holding_another_run_is_refused_and_left_as_it_was(capsys, tmp_path, frames, earlier_run):
    out = tmp_path / "out"
    shutil.copytree(earlier_run, out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    code, _, err = run_cli(capsys, "run", frames, "--out", out, "--max-frames", 2, *FAST)
    assert code == 2 and "Traceback" not in err
    assert f"option --out {out}: holds another run's outputs (frames/, depth/, points.ply, trajectory_tum.txt, ...)" \
        in err and "--overwrite" in err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_overwrite_replaces_the_earlier_run_and_keeps_the_users_files(capsys, tmp_path, frames, earlier_run):
    out = tmp_path / "out"
    shutil.copytree(earlier_run, out)
    code, _, err = run_cli(capsys, "run", frames, "--out", out, "--max-frames", 2, "--overwrite", *FAST)
    assert code == 0, err
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["frame_0000.npz", "frame_0001.npz"]  # not 4
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["frame_0000.png", "frame_0001.png"]
    assert eio.read_json(out / "summary.json")["frames"] == 2
    assert not any("earlier run" in w for w in eio.read_json(out / "summary.json")["warnings"])
    assert (out / "notes.txt").read_text() == "the user's own file"


def test_a_folder_with_only_other_files_or_empty_output_folders_is_not_another_run(tmp_path):
    out = tmp_path / "out"
    (out / "frames").mkdir(parents=True)
    (out / "notes.txt").write_text("x")
    assert runner.outputs.refuse_earlier_run(out, overwrite=False) == []
    (out / "frames" / "frame_0000.npz").write_bytes(b"")
    with pytest.raises(RunError, match="holds another run's outputs"):
        runner.outputs.refuse_earlier_run(out, overwrite=False)


def test_resume_and_overwrite_together_are_refused(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", "--resume", str(tmp_path), "--overwrite"])
    assert exit_info.value.code == 2 and "give one of them" in capsys.readouterr().err


@pytest.mark.parametrize("damage", [pytest.param("removed", marks=pytest.mark.slow), "truncated"])  # a process each
def test_a_damaged_checkpoint_is_told_from_another_config_in_one_line(tmp_path, damage):
    """A data file of a converted checkpoint removed or cut short: "damaged", naming the file, in a fresh
    process (what orbax's and TensorStore's threads print at exit is seen too)."""
    from evict3r_jax import config, model
    from weights_convert.checkpoint import save_checkpoint

    cfg = config.tiny()
    ckpt = save_checkpoint(tmp_path / "ckpt", model.init_params(cfg, seed=0), cfg)
    data = sorted((p for p in Path(ckpt).rglob("*") if p.is_file() and not p.name.endswith(".json")
                   and "metadata" not in p.name), key=lambda p: -p.stat().st_size)
    victim = data[0]
    if damage == "removed":
        victim.unlink()
    else:
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    result = subprocess.run([sys.executable, "-m", "evict3r_jax.cli", "run", "--example", "--example-frames", "2",
                             "--size", "56", "--out", str(tmp_path / "out"), "--checkpoint", str(ckpt),
                             "--no-compilation-cache", "--quiet"],
                            capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=600)
    assert result.returncode == 2, result.stderr
    assert "is damaged" in result.stderr and (victim.name in result.stderr or "data file" in result.stderr)
    assert ("missing" if damage == "removed" else "truncated") in result.stderr, result.stderr
    assert "does not match its config" not in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert not (tmp_path / "out" / "frames").exists()   # refused before anything was streamed
