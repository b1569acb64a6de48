"""`evict3r-jax run IN1 IN2 ... --out DIR`: several inputs of one frame size as members of one compiled program,
each into DIR/<name>, the shorter one finishing early; every file as a run of that input alone writes it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evict3r_jax import cli, example, runner
from evict3r_jax import io as eio
from evict3r_jax.runner import many

SIZE = 56
COMMON = ["--size", str(SIZE), "--random-weights", "--budget", "0.5", "--no-compilation-cache", "-q"]
LENGTHS = {"a": 5, "b": 3}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    for name, frames in LENGTHS.items():
        example.write_example(root / name, frames, runner.example_size(SIZE))
    return root


def npz_files(folder):
    return sorted(p.relative_to(folder) for p in (folder / "frames").glob("*.npz"))


def test_members_write_what_each_input_alone_writes(inputs, tmp_path):
    both = tmp_path / "both"
    (tmp_path / "list.txt").write_text(f"{inputs / 'a'}\n# a comment\n\n{inputs / 'b'}\n")
    assert cli.main(["run", "--inputs", str(tmp_path / "list.txt"), "--out", str(both), *COMMON]) == 0
    for name, frames in LENGTHS.items():
        alone = tmp_path / f"alone_{name}"
        assert cli.main(["run", str(inputs / name), "--out", str(alone), *COMMON]) == 0
        member = both / name
        assert npz_files(member) == npz_files(alone) and len(npz_files(member)) == frames   # b ended early
        for rel in npz_files(alone):
            a, b = eio.read_frame_npz(alone / rel), eio.read_frame_npz(member / rel)
            assert a.keys() == b.keys()
            for key in a:
                np.testing.assert_allclose(b[key], a[key], rtol=1e-5, atol=1e-6, err_msg=f"{name} {rel} {key}")
        summary, reference = (json.loads((folder / "summary.json").read_text()) for folder in (member, alone))
        assert summary["completed"] and summary["frames"] == frames
        for key in ("evicted_tokens_per_layer", "valid_tokens_per_layer", "frame_names"):
            assert summary[key] == reference[key], key
        assert (member / "trajectory_tum.txt").exists() and (member / "points.ply").exists()


def test_inputs_of_other_sizes_or_unsupported_options_are_refused(inputs, tmp_path, capsys):
    from PIL import Image

    other = tmp_path / "square"   # 1:1 frames: another model input size than the 4:3 example's
    other.mkdir()
    for i in range(2):
        Image.new("RGB", (64, 64), (10 * i, 80, 160)).save(other / f"f{i}.png")
    code = cli.main(["run", str(inputs / "a"), str(other), "--out", str(tmp_path / "x"), *COMMON])
    assert code == 2 and "one frame size" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()   # refused before any folder is made
    code = cli.main(["run", str(inputs / "a"), str(inputs / "b"), "--out", str(tmp_path / "y"), *COMMON,
                     "--track", "grid:2"])
    assert code == 2 and "--track: not with several inputs" in capsys.readouterr().err


def test_member_folders_are_named_after_the_inputs_and_unique():
    assert [p.name for p in many.member_folders(["x/scene", "y/scene/", "clip.mp4"], "out")] == \
        ["scene", "scene_2", "clip"]


def test_on_two_devices_the_members_are_stacked_and_sharded(inputs, tmp_path):
    """Two host devices (XLA_FLAGS): the members are one stacked state sharded over both; the frames equal those
    of each input alone (the test above: the same within 1e-5)."""
    import os
    import subprocess
    import sys

    both = tmp_path / "both"
    code = ("import sys; from evict3r_jax import cli; sys.exit(cli.main(sys.argv[1:]))")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", code, "run", str(inputs / "a"), str(inputs / "b"), "--out",
                             str(both), *COMMON[:-1], "--log-level", "info"], env=env, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "stacked at" in result.stderr and "over 2 devices" in result.stderr, result.stderr[-3000:]
    alone = tmp_path / "alone_a"
    assert cli.main(["run", str(inputs / "a"), "--out", str(alone), *COMMON]) == 0
    for rel in npz_files(alone):
        a, b = eio.read_frame_npz(alone / rel), eio.read_frame_npz(both / "a" / rel)
        for key in ("depth", "world_points", "extrinsic"):
            np.testing.assert_allclose(b[key], a[key], rtol=1e-4, atol=1e-5, err_msg=f"{rel} {key}")
    assert len(npz_files(both / "b")) == LENGTHS["b"]


def test_out_of_memory_allocating_any_members_state_is_the_memory_message(inputs, tmp_path, capsys, monkeypatch):
    """Every member's state is allocated inside the out-of-memory handling: a RESOURCE_EXHAUSTED on the second
    member's state gives the memory message (exit 3), not an internal error with a traceback."""
    import jax
    import jax.numpy as jnp

    from evict3r_jax.runner import plan as plan_module

    real = plan_module.CachePlan.make_state
    allocations = []

    def make_state(self, *args, **kwargs):
        if not isinstance(jnp.zeros(()), jax.core.Tracer):   # a real allocation, not eval_shape's shapes
            allocations.append(self)
            if len(allocations) == 2:
                raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1.00GiB")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(plan_module.CachePlan, "make_state", make_state)
    code = cli.main(["run", str(inputs / "a"), str(inputs / "b"), "--out", str(tmp_path / "o"), *COMMON])
    err = capsys.readouterr().err
    assert code == 3 and len(allocations) == 2, err
    assert "out of memory allocating the model and the stream state" in err and "--budget" in err
    assert "Traceback" not in err
