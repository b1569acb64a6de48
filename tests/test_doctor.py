"""`evict3r-jax doctor`: the report's fields on this CPU, and a kernel that fails its self-check falling back to
the XLA form in ``stream.make_step(..., attention="auto")`` with one warning naming the reason."""

from __future__ import annotations

import json
import re
import warnings

import jax
import jax.numpy as jnp
import pytest

from evict3r_jax import config as config_lib
from evict3r_jax import doctor, model, stream
from evict3r_jax.budgets import Budget
from evict3r_jax.kernels import cpu_attention

BUILT = cpu_attention.unavailable_reason() is None


@pytest.fixture
def fresh_self_check():
    """The self-check runs once per process; a test that breaks a kernel reruns it and leaves it rerun after."""
    doctor.kernel_failures.cache_clear()
    yield
    doctor.kernel_failures.cache_clear()


def test_report_fields_on_this_machine():
    data = doctor.report()
    assert data["backend"] == jax.default_backend() and data["platform"] == "cpu"
    assert data["devices"] and data["versions"]["jax"] == jax.__version__
    assert data["cpu_kernels"]["built"] is BUILT
    uses = {(p["use"], p["dtype"]): p["kernel"] for p in data["paths"]}
    assert set(uses) == {(use, dtype) for use in ("cache attention", "cache attention + statistic",
                                                  "unmasked attention") for dtype in ("float32", "bfloat16")}
    if BUILT:
        assert set(uses.values()) == {"cpu"}
        # Every selected kernel ran against the float64 reference and agreed within its dtype's tolerance.
        assert {(c["kernel"], c["use"], c["dtype"]) for c in data["checks"]} == {("cpu", *key) for key in uses}
        for check in data["checks"]:
            assert check["ok"] and 0 < check["rel_error"] <= doctor.TOLERANCE[check["dtype"]], check
    assert data["ok"] is all(c["ok"] for c in data["checks"])
    text = doctor.format_report(data)
    assert "attention paths" in text and "self-check against XLA" in text
    assert text.splitlines()[-1] == "all checks passed"


def test_paths_for_an_accelerator_from_this_machine():
    cuda = {(p.use, p.dtype): p for p in doctor.attention_paths("cuda")}
    assert cuda["cache attention + statistic", "bfloat16"].kernel == "flash"
    assert "Triton" in cuda["cache attention", "float32"].why
    # No cuDNN in this jaxlib: dot_product_attention's XLA form, and the reason says so.
    assert cuda["unmasked attention", "bfloat16"].kernel == "xla" and "cuDNN" in cuda["unmasked attention",
                                                                                      "bfloat16"].why
    tpu = {p.use: p for p in doctor.attention_paths("tpu", dtypes=("bfloat16",))}
    assert tpu["cache attention"].kernel == "flash" and "Mosaic" in tpu["cache attention"].why
    assert tpu["unmasked attention"].kernel == "einsum"


def test_a_failed_check_is_reported_with_its_reason():
    def broken():
        raise RuntimeError("triton: unsupported compute capability")

    check = doctor._check("flash", "cache attention", "bfloat16", broken)
    assert not check.ok and check.rel_error is None and "compute capability" in check.error
    wrong = doctor._check("flash", "cache attention", "float32", lambda: 0.3)
    assert not wrong.ok and "above" in wrong.error
    assert doctor.failures([check, wrong]) == {"flash": f"cache attention, bfloat16: {check.error}"}


def test_doctor_command_prints_json_and_exits_0(capsys):
    assert doctor.main(["--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["ok"] and {"backend", "devices", "versions", "paths", "checks", "cpu_kernels"} <= set(data)


def _tiny_step_calls(step_fn):
    cfg = config_lib.tiny()
    state = jax.eval_shape(lambda: stream.init_state(cfg, (28, 28), policy="evict3r", budget=Budget.tokens(64)))
    text = step_fn.trace(model.abstract_params(cfg), state,
                         jax.ShapeDtypeStruct((28, 28, 3), jnp.float32)).lower().as_text()
    return set(re.findall(r"stablehlo\.custom_call @([\w$.]+)\(", text))


@pytest.mark.skipif(not BUILT, reason="CPU kernels not built")
def test_a_kernel_failing_to_compile_falls_back_to_xla_with_one_warning(monkeypatch, fresh_self_check):
    assert cpu_attention.TARGET in _tiny_step_calls(stream.make_step(config_lib.tiny(), policy="evict3r"))

    def fails_to_compile(*args, **kwargs):
        raise RuntimeError("LLVM ERROR: cannot select (forced)")

    monkeypatch.setattr(cpu_attention, "cache_attention", fails_to_compile)
    doctor.kernel_failures.cache_clear()
    with pytest.warns(RuntimeWarning, match=r"kernel 'cpu' failed its self-check .*cannot select \(forced\)"):
        step_fn = stream.make_step(config_lib.tiny(), policy="evict3r")
    calls = _tiny_step_calls(step_fn)
    assert not {cpu_attention.TARGET, cpu_attention.TARGET_BF16, cpu_attention.TARGET_SELECT} & calls, calls
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per process, not per step
        stream.make_step(config_lib.tiny(), policy="none")
    entry = doctor.run_entry("float32")
    assert entry["paths"]["cache attention"] == "blocked" and "forced" in entry["fallbacks"]["cpu"]


@pytest.mark.skipif(not BUILT, reason="CPU kernels not built")
def test_a_kernel_that_disagrees_falls_back(monkeypatch, fresh_self_check):
    real = cpu_attention.cache_attention

    def off_by_a_tenth(*args, **kwargs):
        out, totals = real(*args, **kwargs)
        return out * 1.1, totals

    monkeypatch.setattr(cpu_attention, "cache_attention", off_by_a_tenth)
    with pytest.warns(RuntimeWarning, match="relative error"):
        assert doctor.failed_kernels() == {"cpu"}
