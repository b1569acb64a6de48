"""The streaming step a GPU or TPU would compile, built and lowered on this CPU (``make_step(platform=...)``), and
what is inside it: the Pallas kernel as Triton (cuda) or Mosaic (tpu) for the attention over the cache, with the
statistic's second result where the policy reads one, cuDNN's fused attention for the unmasked attentions on cuda,
and no CPU custom call. Lowering only (no compile): the parameters and states are ``jax.ShapeDtypeStruct``s, so no
1B weights are allocated."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import pytest

from evict3r_jax import config as config_lib
from evict3r_jax import hardware, model, stream, sweep
from evict3r_jax.budgets import Budget
from evict3r_jax.kernels import cpu_attention

TRITON = "__gpu$xla.gpu.triton"
CUDNN = "__cudnn$fmhaSoftmax"
MOSAIC = "tpu_custom_call"
CPU_CALLS = {cpu_attention.TARGET, cpu_attention.TARGET_BF16, cpu_attention.TARGET_SELECT}
HW = (392, 518)  # 518x392, the 1B model's frames


def custom_calls(text: str) -> dict[str, set[int]]:
    """{custom call target: the result counts it is called with} in lowered StableHLO text."""
    calls: dict[str, set[int]] = {}
    for results, target in re.findall(r"%[\w#]+(?::(\d+))? = stablehlo\.custom_call @([\w$.]+)\(", text):
        calls.setdefault(target, set()).add(int(results or 1))
    return calls


@pytest.fixture
def cudnn_present(monkeypatch):
    """This CPU's jaxlib has no CUDA plugin to report cuDNN's version, so the step is built as on a GPU with
    cuDNN 9.8: the selection (``hardware.cudnn_version``) and jax's own check read that version."""
    from jax._src.cudnn import fused_attention_stablehlo

    monkeypatch.setattr(hardware, "cudnn_version", lambda: 90800)
    monkeypatch.setattr(fused_attention_stablehlo, "check_cudnn_version", lambda: 90800)


@pytest.fixture(scope="module")
def one_b():
    """(config, bf16 parameter structs, frame struct) of streamvggt_1b at 518x392."""
    cfg = config_lib.streamvggt_1b()
    params = jax.eval_shape(lambda p: model.cast_params(p, jnp.bfloat16), model.abstract_params(cfg))
    return cfg, params, jax.ShapeDtypeStruct((*HW, 3), jnp.float32)


def _state(cfg, policy):
    if policy == "none":
        return jax.eval_shape(lambda: stream.init_state(cfg, HW, 8, dtype=jnp.bfloat16))
    return jax.eval_shape(lambda: stream.init_state(cfg, HW, policy=policy, budget=Budget.tokens(8000),
                                                    dtype=jnp.bfloat16))


def _lowered_step(one_b, platform, policy):
    cfg, params, frame = one_b
    step_fn = stream.make_step(cfg, policy=policy, platform=platform)
    return step_fn.trace(params, _state(cfg, policy), frame).lower(lowering_platforms=(platform,)).as_text()


def _check_calls(calls, platform, with_statistic):
    assert not CPU_CALLS & set(calls), calls
    if platform == "cuda":
        # The statistic is the kernel's second result (per-query-tile partial totals).
        assert calls.get(TRITON) == {2 if with_statistic else 1}, calls
        assert CUDNN in calls, calls          # DINO's and the frame blocks' unmasked attention
        assert MOSAIC not in calls
    else:
        assert calls.get(MOSAIC) == {2 if with_statistic else 1}, calls
        assert TRITON not in calls and CUDNN not in calls, calls


SLOW = pytest.mark.slow  # each 1B lowering takes 2-5 s here; one case stays in the default suite


@pytest.mark.parametrize("platform,policy", [
    ("cuda", "evict3r"),
    pytest.param("tpu", "evict3r", marks=SLOW),
    pytest.param("cuda", "none", marks=SLOW),
    pytest.param("tpu", "none", marks=SLOW),
])
def test_1b_step_lowers_to_the_accelerator_kernels(one_b, cudnn_present, platform, policy):
    calls = custom_calls(_lowered_step(one_b, platform, policy))
    _check_calls(calls, platform, with_statistic=policy != "none")


@SLOW
@pytest.mark.parametrize("platform", ["cuda", "tpu"])
def test_1b_stacked_sweep_lowers_to_the_accelerator_kernels(one_b, cudnn_present, platform):
    cfg, params, frame = one_b
    states = jax.eval_shape(lambda: sweep.init_sweep(cfg, HW, "evict3r", [Budget.tokens(b) for b in (4000, 8000)],
                                                     layout="stacked", dtype=jnp.bfloat16))
    step_all = sweep.make_sweep_step(cfg, "evict3r")
    with hardware.building_for(platform):  # the sweep is traced here, so its kernels are chosen for platform
        text = step_all.trace(params, states, frame).lower(lowering_platforms=(platform,)).as_text()
    _check_calls(custom_calls(text), platform, with_statistic=True)


@SLOW
def test_without_cudnn_the_unmasked_attention_is_xla(one_b):
    """No cuDNN version (this jaxlib): the cuda step keeps the Triton kernel and leaves unmasked attention to XLA."""
    calls = custom_calls(_lowered_step(one_b, "cuda", "none"))
    assert calls.get(TRITON) == {1} and CUDNN not in calls and not CPU_CALLS & set(calls), calls


@pytest.mark.skipif(cpu_attention.unavailable_reason() is not None, reason="CPU kernels not built")
def test_cpu_step_holds_the_cpu_calls_the_accelerator_steps_lack():
    """The control: built for "cpu", the same detector finds the C++ kernels (so their absence above means it)."""
    cfg = config_lib.tiny()
    params = model.abstract_params(cfg)
    state = jax.eval_shape(lambda: stream.init_state(cfg, (28, 28), policy="evict3r", budget=Budget.tokens(64)))
    text = stream.make_step(cfg, policy="evict3r", platform="cpu").trace(
        params, state, jax.ShapeDtypeStruct((28, 28, 3), jnp.float32)).lower(lowering_platforms=("cpu",)).as_text()
    calls = custom_calls(text)
    assert {cpu_attention.TARGET, cpu_attention.TARGET_SELECT} <= set(calls), calls
    assert TRITON not in calls and MOSAIC not in calls


def test_unknown_platform_is_refused():
    with pytest.raises(ValueError, match="platform must be one of"):
        stream.make_step(config_lib.tiny(), platform="metal")
