"""Per-op parity against upstream-made goldens (tests/golden/ops.npz): about 1e-5 per op."""

import os

import numpy as np
import jax.numpy as jnp
import pytest

import goldens
from evict3r_jax import dinov2, geometry, layers
from evict3r_jax.heads import dpt

OPS = np.load(f"{goldens.GOLDEN_DIR}/ops.npz")
TOL = 1e-5


def nchw(x):
    return jnp.asarray(np.asarray(x).transpose(0, 2, 3, 1))


def to_nchw(x):
    return np.asarray(x).transpose(0, 3, 1, 2)


def conv_params(sd, prefix):
    out = {"kernel": jnp.asarray(sd[f"{prefix}.weight"].transpose(2, 3, 1, 0))}
    if f"{prefix}.bias" in sd:
        out["bias"] = jnp.asarray(sd[f"{prefix}.bias"])
    return out


def sub_sd(prefix):
    return {k[len(prefix):]: OPS[k] for k in OPS.files if k.startswith(prefix)}


def test_rope_2d():
    pos = OPS["rope/pos"][0].astype(np.int32)
    out = layers.rope_2d(jnp.asarray(OPS["rope/x"]), jnp.asarray(pos), 100.0)
    assert goldens.rel_err(out, OPS["rope/out"]) < TOL
    # The specials sit at (0, 0): identity rotation.
    np.testing.assert_array_equal(np.asarray(out)[..., :5, :], OPS["rope/x"][..., :5, :])


def test_attention_with_qk_norm_and_rope():
    sd = sub_sd("attn/sd/")
    p = {"qkv": {"kernel": sd["qkv.weight"].T, "bias": sd["qkv.bias"]},
         "proj": {"kernel": sd["proj.weight"].T, "bias": sd["proj.bias"]},
         "q_norm": {"scale": sd["q_norm.weight"], "bias": sd["q_norm.bias"]},
         "k_norm": {"scale": sd["k_norm.weight"], "bias": sd["k_norm.bias"]}}

    def run(x, pos, allowed=None):
        q, k, v = layers.project_qkv(p, jnp.asarray(x), 2, jnp.asarray(pos.astype(np.int32)), 100.0)
        o = jnp.moveaxis(layers.attend(q, k, v, allowed), -3, -2)
        return layers.linear(p["proj"], o.reshape(*o.shape[:-2], -1))

    assert goldens.rel_err(run(OPS["attn/x"], OPS["attn/pos"][0]), OPS["attn/out"]) < TOL
    frame = jnp.arange(34) // 17
    masked = run(OPS["attn/x2"], OPS["attn/pos2"][0], layers.frame_causal_allowed(frame, frame))
    assert goldens.rel_err(masked, OPS["attn/out2_masked"]) < TOL
    assert goldens.rel_err(masked, OPS["attn/out2_cached"]) < TOL


@pytest.mark.parametrize("hw", ["392x518", "294x518", "518x518", "518x392", "560x616", "196x280"])
def test_pos_embed_interpolation_518(hw):
    h, w = (int(s) for s in hw.split("x"))
    out = dinov2.interpolate_pos_embed(jnp.asarray(OPS["pe_518/pos_embed"]), (h // 14, w // 14))
    assert goldens.rel_err(out, OPS[f"pe_518/out_{hw}"]) < TOL


def test_pos_embed_interpolation_tiny_grid():
    out = dinov2.interpolate_pos_embed(jnp.asarray(OPS["pe_tiny/pos_embed"]), (4, 6))
    assert goldens.rel_err(out, OPS["pe_tiny/out_56x84"]) < TOL


@pytest.mark.parametrize("size,key", [((14, 20), "out_14x20"), ((10, 14), "out_scale2")])
def test_bilinear_align_corners(size, key):
    out = dpt.resize_bilinear_align_corners(nchw(OPS["interp/x"]), size)
    assert goldens.rel_err(to_nchw(out), OPS[f"interp/{key}"]) < TOL


def test_residual_conv_unit_relu_skip_quirk():
    sd = sub_sd("rcu/sd/")
    p = {"conv1": conv_params(sd, "conv1"), "conv2": conv_params(sd, "conv2")}
    x = nchw(OPS["rcu/x"])
    out = dpt.residual_conv_unit(p, x)
    assert goldens.rel_err(to_nchw(out), OPS["rcu/out"]) < TOL
    # The textbook "+ x" skip is measurably different: the quirk is what the golden pins.
    textbook = out - jnp.maximum(x, 0) + x
    assert goldens.rel_err(to_nchw(textbook), OPS["rcu/out"]) > 1e-2


@pytest.mark.parametrize("case,key,size", [("ffb_res", "out_size_9x13", (9, 13)), ("ffb_res", "out_scale2", (10, 14)),
                                           ("ffb_nores", "out_size_5x7", (5, 7)), ("ffb_nores", "out_scale2", (6, 8))])
def test_feature_fusion_block(case, key, size):
    sd = sub_sd(f"{case}/sd/")
    p = {"out_conv": conv_params(sd, "out_conv")}
    for unit in ("resConfUnit1", "resConfUnit2"):
        if f"{unit}.conv1.weight" in sd:
            p[unit] = {c: conv_params(sd, f"{unit}.{c}") for c in ("conv1", "conv2")}
    skip = nchw(OPS[f"{case}/x1"]) if case == "ffb_res" else None
    out = dpt.fusion_block(p, nchw(OPS[f"{case}/x0"]), skip, size)
    assert goldens.rel_err(to_nchw(out), OPS[f"{case}/{key}"]) < TOL


def test_uv_position_embedding():
    assert goldens.rel_err(dpt.uv_pos_embed(4, 6, 16, 84 / 56), OPS["uv/embed_w6_h4_c16"]) < TOL
    assert goldens.rel_err(dpt.uv_pos_embed(56, 84, 8, 84 / 56), OPS["uv/embed_w84_h56_c8"]) < TOL


def test_pose_encoding_to_extrinsics_intrinsics_and_back():
    extr, intr = geometry.pose_encoding_to_extri_intri(jnp.asarray(OPS["pose/enc"]), (56, 84))
    assert goldens.rel_err(extr, OPS["pose/extrinsics"]) < TOL
    assert goldens.rel_err(intr, OPS["pose/intrinsics"]) < TOL
    enc = geometry.extri_intri_to_pose_encoding(OPS["pose/extrinsics"], OPS["pose/intrinsics"], (56, 84))
    assert goldens.rel_err(enc, OPS["pose/enc_roundtrip"]) < TOL


def test_quaternion_conversions_every_branch():
    assert goldens.rel_err(geometry.quat_to_mat(OPS["rot/quat"]), OPS["rot/mat"]) < TOL
    assert goldens.rel_err(geometry.mat_to_quat(OPS["rot/mat"]), OPS["rot/quat_from_mat"]) < TOL
    assert goldens.rel_err(geometry.mat_to_quat(jnp.asarray(OPS["rot/mat"])), OPS["rot/quat_from_mat"]) < TOL


def test_fused_attention_equals_attend():
    """The GPU path of unmasked attention (jax.nn.dot_product_attention, run here on CPU) equals the einsum form."""
    rng = np.random.default_rng(0)
    for shape in [(2, 3, 4, 37, 16), (4, 37, 16)]:
        q, k, v = (jnp.asarray(rng.normal(size=shape).astype(np.float32)) for _ in range(3))
        np.testing.assert_allclose(np.asarray(layers.fused_attention(q, k, v)), np.asarray(layers.attend(q, k, v)),
                                   atol=1e-5)


def test_bf16_linear_same_arithmetic_either_form(monkeypatch):
    """A bf16 linear runs as a native bf16 dot (AMX CPUs, GPU) or as an f32 dot of the bf16-rounded operands
    (other CPUs). Both are bf16 products summed in f32: they agree to one bf16 rounding of the result, and both
    lie within bf16 rounding of the float64 product of the rounded operands."""
    from evict3r_jax import hardware

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((3, 37, 96)), jnp.float32)
    p = {"kernel": jnp.asarray(rng.standard_normal((96, 40)) / 10, jnp.bfloat16),
         "bias": jnp.asarray(rng.standard_normal(40), jnp.float32)}
    exact = (np.asarray(x.astype(jnp.bfloat16), np.float64) @ np.asarray(p["kernel"], np.float64)
             + np.asarray(p["bias"], np.float64))
    outs = {}
    for choice in ("native", "f32"):
        monkeypatch.setenv("EVICT3R_BF16_MATMUL", choice)
        hardware.fast_bf16_matmul.cache_clear()
        y = layers.linear(p, x)
        assert y.dtype == jnp.bfloat16
        outs[choice] = np.asarray(y, np.float64)
        np.testing.assert_allclose(outs[choice], exact, rtol=2 ** -8, atol=2 ** -8 * np.abs(exact).max())
    hardware.fast_bf16_matmul.cache_clear()
    np.testing.assert_allclose(outs["native"], outs["f32"], rtol=2 ** -7, atol=1e-3)
    monkeypatch.setenv("EVICT3R_BF16_MATMUL", "fast")
    with pytest.raises(ValueError, match="EVICT3R_BF16_MATMUL"):
        hardware.fast_bf16_matmul()
    hardware.fast_bf16_matmul.cache_clear()


def test_release_free_heap_gives_freed_pages_back():
    """After a fragmenting alloc/free pattern (every 16th block kept, so glibc cannot shrink the heap's top on its
    own), release_free_heap returns the freed blocks' pages: the process's resident memory falls."""
    from evict3r_jax import hardware

    def resident_mib():
        return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    blocks = [bytearray(64 * 1024) for _ in range(4096)]  # 256 MiB of heap blocks (below glibc's mmap threshold)
    kept = blocks[::16]
    del blocks
    before = resident_mib()
    if not hardware.release_free_heap():
        pytest.skip("no glibc malloc_trim here")
    after = resident_mib()
    assert before - after > 100, (before, after)
    assert len(kept) == 256
