"""Every command line the README's "The tool" section and ``run --help`` show, run at tiny size: each must exit 0
with no traceback and no ``--- Logging error ---`` (a bad %-format in a log call prints one and carries on, so
nothing else notices it).

The lines run as written, in a scratch folder that holds what they name (``frames/``, ``video.mp4``, a
``checkpoints.pth`` of the tiny preset), with ``--size``, ``--max-frames`` and ``--preset tiny`` appended (argparse
keeps the last of a repeated option) and the real-model byte budget scaled to the tiny model. Lines whose
arguments are placeholders for a user's data (``eval ... --data ROOT``) run with ``--help``.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import goldens
from evict3r_jax import cli, example, runner

ROOT = Path(__file__).resolve().parents[1]
SIZE = 56                          # 56x42 frames: 17 tokens per frame in the tiny preset
TINY = ["--size", str(SIZE), "--no-compilation-cache", "--max-frames", "4", "--example-frames", "4"]
# Values meant for the real model, scaled to the tiny one (512MB would allocate a cache of ~470k tokens).
SCALED_VALUES = {"512MB": "100KB"}
PLACEHOLDERS = ("ROOT", "CKPT")    # a user's data: such lines run with --help
CONSOLE_FAULTS = ("Traceback", "--- Logging error ---")


def readme_tool_commands() -> list[str]:
    """The evict3r-jax lines of the first code block under README's "## The tool"."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## The tool", 1)[1]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    return [line.split("#", 1)[0].strip() for line in block.splitlines() if line.startswith("evict3r-jax ")]


def help_example_commands() -> list[str]:
    """The evict3r-jax lines of ``run --help``'s examples."""
    text = cli.build_parser()._subparsers._group_actions[0].choices["run"].format_help()
    return [line.split("#", 1)[0].strip() for line in text.splitlines() if line.strip().startswith("evict3r-jax ")]


def tiny_argv(line: str) -> list[str]:
    argv = [SCALED_VALUES.get(word, word) for word in shlex.split(line)[1:]]
    if any(word in PLACEHOLDERS for word in argv):
        return [word for word in argv if not word.startswith("-") and word not in PLACEHOLDERS][:2] + ["--help"]
    if argv[0] == "run":
        argv += TINY + (["--preset", "tiny"] if "--checkpoint" in argv or "--example" in argv else [])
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


def ordered(lines: list[str]) -> list[str]:
    """Convert lines first: the run lines load what they write."""
    return sorted(dict.fromkeys(lines), key=lambda line: not line.startswith("evict3r-jax convert"))


def test_the_documented_lines_are_found():
    lines = readme_tool_commands()
    assert len(lines) >= 7 and any("--budget" in line for line in lines)
    assert help_example_commands()


def test_every_documented_command_runs_with_a_clean_console(scratch, monkeypatch, capsys):
    monkeypatch.chdir(scratch)
    for line in ordered(readme_tool_commands() + help_example_commands()):
        argv = tiny_argv(line)
        try:
            code = cli.main(argv)
        except SystemExit as exit_info:   # --help
            code = exit_info.code
        captured = capsys.readouterr()
        console = captured.out + captured.err
        assert code == 0, (line, argv, console)
        for fault in CONSOLE_FAULTS:
            assert fault not in console, (line, argv, console)
        if argv[0] == "run" and "--budget" in argv:   # a budget alone runs the default policy, and says so
            out = argv[argv.index("--out") + 1]
            summary = runner.eio.read_json(Path(out) / "summary.json")
            assert summary["model"]["policy"] == "evict3r" and "policy evict3r" in captured.out, console


def test_a_budget_without_a_policy_runs_evict3r(tmp_path, capsys):
    code = cli.main(["run", "--example", "--out", str(tmp_path / "out"), "--budget", "40tok", "--quiet", *TINY])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = runner.eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["model"]["policy"] == "evict3r" and summary["model"]["budget"] == "40tok"
    assert sum(summary["evicted_tokens_per_layer"]) > 0
    assert re.search(r"policy evict3r, budget 40tok", captured.out), captured.out
