"""Every command line the README's "Quick start" section and ``run --help`` show, run at tiny size: each must exit 0
with no traceback and no ``--- Logging error ---`` (a bad %-format in a log call prints one and carries on, so
nothing else notices it).

The lines run as written, in a scratch folder that holds what they name (``frames/``, ``video.mp4``, a
``checkpoints.pth`` of the tiny preset), with ``--size`` and ``--max-frames`` appended (argparse keeps the last of
a repeated option), ``--preset tiny`` for the torch checkpoint, and the real-model byte budget scaled to the tiny
model. A hub name (``--checkpoint hf:lch01/StreamVGGT``, a 5 GB download) is replaced by that tiny
``checkpoints.pth``: the rest of the line runs as written (the download has tests of its own). Lines without
``--checkpoint`` run the shipped weights (preset small), as a user's would, or random tiny ones with
``--random-weights``. Lines whose arguments are placeholders for a user's data (``eval ... --data ROOT``)
run with ``--help``.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import goldens
from evict3r_jax import cli, example, runner
from evict3r_jax.budgets import Budget, bytes_per_slot, plan_cache
from evict3r_jax.runner import pipeline

ROOT = Path(__file__).resolve().parents[1]
SIZE = 56                          # 56x42 frames: 17 tokens per frame in the tiny preset
TINY = ["--size", str(SIZE), "--no-compilation-cache", "--max-frames", "4", "--example-frames", "4"]
BUDGET = 0.3                       # README's fraction; the byte budget below is scaled to the same capacity


def tiny_bytes_budget() -> str:
    """A byte budget whose cache has the capacity of --budget 0.3 over 4 frames: the same compiled step, and the
    real-model 512MB would allocate a cache of ~470k tokens."""
    cfg = runner.config_lib.tiny()
    capacity = plan_cache(cfg, (42, SIZE), Budget.fraction(BUDGET, 4)).capacity
    return f"{capacity * cfg.depth * bytes_per_slot(cfg, jnp.float32, jnp.float32)}B"


SCALED_VALUES = {"512MB": tiny_bytes_budget()}
PLACEHOLDERS = ("ROOT", "CKPT")    # a user's data: such lines run with --help
HUB_PREFIX = "hf:"                 # a hub checkpoint: the scratch folder's tiny torch file stands in for it
CONSOLE_FAULTS = ("Traceback", "--- Logging error ---")


def readme_tool_commands() -> list[str]:
    """The evict3r-jax lines of the first code block under README's "## Quick start"."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    return [line.split("#", 1)[0].strip() for line in block.splitlines() if line.startswith("evict3r-jax ")]


def help_example_commands() -> list[str]:
    """The evict3r-jax lines of ``run --help``'s examples."""
    text = cli.build_parser()._subparsers._group_actions[0].choices["run"].format_help()
    return [line.split("#", 1)[0].strip() for line in text.splitlines() if line.strip().startswith("evict3r-jax ")]


def tiny_argv(line: str) -> list[str]:
    argv = [SCALED_VALUES.get(word, word) for word in shlex.split(line)[1:]]
    argv = ["checkpoints.pth" if word.startswith(HUB_PREFIX) else word for word in argv]
    if any(word in PLACEHOLDERS for word in argv):
        return [word for word in argv if not word.startswith("-") and word not in PLACEHOLDERS][:2] + ["--help"]
    if "--checkpoint-every" in argv:
        argv += ["--checkpoint-every", "2"]   # a point before the interruption at frame 3
    if argv[0] == "run":
        argv += TINY + (["--preset", "tiny"] if "--checkpoint" in argv else [])
        if "--checkpoint" in argv and Path(argv[argv.index("--checkpoint") + 1]).is_dir():
            argv.remove("--preset"), argv.remove("tiny")   # a converted checkpoint names its own preset
    if argv[0] == "convert":
        argv += ["--preset", "tiny"]
    return argv


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A folder holding what the documented lines name, with the converted checkpoint they expect."""
    folder = tmp_path_factory.mktemp("documented")
    example.write_example(folder / "frames", 4, runner.example_size(SIZE))
    write_video(folder / "video.mp4", folder / "frames")
    torch = pytest.importorskip("torch")
    _, state_dict, _, _ = goldens.load("tiny_conv")
    torch.save({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state_dict.items()},
               folder / "checkpoints.pth")
    return folder


def write_video(path: Path, frames: Path):
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=5)
        stream.width, stream.height, stream.pix_fmt = 56, 42, "yuv420p"
        for frame_path in sorted(frames.glob("frame_*.png")):
            container.mux(stream.encode(av.VideoFrame.from_image(Image.open(frame_path).convert("RGB"))))
        container.mux(stream.encode(None))


def expanded(line: str) -> list[str]:
    """A line with ``{a,b,c}`` alternatives, as one line per alternative."""
    match = re.search(r"\{([^}]*)\}", line)
    if match is None:
        return [line]
    return [line[:match.start()] + choice + line[match.end():] for choice in match.group(1).split(",")]


def ordered(lines: list[str]) -> list[str]:
    """Alternatives expanded, convert lines first: the run lines load what they write."""
    lines = [one for line in lines for one in expanded(line)]
    return sorted(dict.fromkeys(lines), key=lambda line: not line.startswith("evict3r-jax convert"))


def test_the_documented_lines_are_found():
    lines = readme_tool_commands()
    assert len(lines) >= 7 and any("--budget" in line for line in lines)
    assert any("--checkpoint hf:lch01/StreamVGGT" in line for line in lines)   # the released model, in one flag
    assert help_example_commands()


def interrupted_at(frame_index: int):
    """runner.pipeline.jitted_step whose step raises KeyboardInterrupt (Ctrl-C) at ``frame_index``."""
    real = pipeline.jitted_step

    def patched(cfg, camera_mode="upstream", policy="none"):
        step = real(cfg, camera_mode, policy)

        def step_until(params, state, frame):
            if int(state.step) == frame_index:
                raise KeyboardInterrupt
            return step(params, state, frame)

        return step_until

    return patched


def test_every_documented_command_runs_with_a_clean_console(scratch, monkeypatch, capsys):
    """A line that saves resume points is interrupted at frame 3 (exit 130), so the --resume line after it has a
    run to continue."""
    monkeypatch.chdir(scratch)
    for line in ordered(readme_tool_commands() + help_example_commands()):
        argv = tiny_argv(line)
        interrupt = "--checkpoint-every" in argv
        with monkeypatch.context() as patch:
            if interrupt:
                patch.setattr(pipeline, "jitted_step", interrupted_at(3))
            try:
                code = cli.main(argv)
            except SystemExit as exit_info:   # --help
                code = exit_info.code
        captured = capsys.readouterr()
        console = captured.out + captured.err
        assert code == (130 if interrupt else 0), (line, argv, console)
        if interrupt:
            assert "evict3r-jax run --resume" in captured.err, console
        if "--resume" in argv:
            assert "resumed at frame 2" in captured.out, console
        for fault in CONSOLE_FAULTS:
            assert fault not in console, (line, argv, console)
        if argv[0] == "run" and "--budget" in argv and not interrupt:   # a budget alone runs the default policy, and says so
            out = argv[argv.index("--out") + 1]
            summary = runner.eio.read_json(Path(out) / "summary.json")
            assert summary["model"]["policy"] == "evict3r" and "policy evict3r" in captured.out, console
        if argv[0] == "run" and "--resume" not in argv and not interrupt:   # the weights used, said in its report
            random = "--random-weights" in argv
            assert ("RANDOM WEIGHTS" in captured.out) == random, console
            assert ("trained on generated scenes only" in captured.out) == ("--checkpoint" not in argv and not random)
            if "--example" in argv:
                assert "example vs ground truth" in captured.out, console
