"""Patch embedding: a DINOv2-with-registers encoder (upstream ``DinoVisionTransformer``) or a plain conv."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from evict3r_jax import layers
from evict3r_jax.config import DinoConfig, ModelConfig


class PatchConv(nnx.Module):
    """Conv with kernel = stride = patch size. Kernel stored HWIO: (patch, patch, 3, embed)."""

    def __init__(self, patch: int, dim: int, *, rngs: nnx.Rngs):
        self.proj = nnx.Conv(3, dim, (patch, patch), strides=(patch, patch), padding="VALID", rngs=rngs)


class Dino(nnx.Module):
    def __init__(self, cfg: DinoConfig, patch: int, *, rngs: nnx.Rngs):
        grid = cfg.img_size // patch
        self.patch_embed = PatchConv(patch, cfg.embed_dim, rngs=rngs)
        self.cls_token = nnx.Param(jnp.zeros((1, 1, cfg.embed_dim)))
        self.pos_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(), (1, 1 + grid * grid, cfg.embed_dim)))
        self.register_tokens = nnx.Param(1e-6 * jax.random.normal(rngs.params(),
                                                                  (1, cfg.num_register_tokens, cfg.embed_dim)))
        self.mask_token = nnx.Param(jnp.zeros((1, cfg.embed_dim)))  # unused at inference, kept for the layout
        self.blocks = layers.stacked_blocks(cfg.depth, cfg.embed_dim, cfg.num_heads, cfg.mlp_ratio,
                                            qk_norm=False, init_value=1.0, rngs=rngs)
        self.norm = nnx.LayerNorm(cfg.embed_dim, epsilon=1e-6, rngs=rngs)


def patchify(p: dict, images: Float[Array, "n h w 3"], patch: int) -> Float[Array, "n hw d"]:
    """The stride-=-kernel patch conv as one matmul over non-overlapping patches (row-major grid)."""
    n, h, w, c = images.shape
    x = images.reshape(n, h // patch, patch, w // patch, patch, c).transpose(0, 1, 3, 2, 4, 5)
    x = x.reshape(n, (h // patch) * (w // patch), patch * patch * c)
    return layers.linear({"kernel": p["kernel"].reshape(patch * patch * c, -1), "bias": p["bias"]}, x)


def interpolate_pos_embed(pos_embed: Float[Array, "1 t d"], grid_hw: tuple[int, int]) -> Float[Array, "1 t2 d"]:
    """Resize the square patch grid of a positional embedding to ``grid_hw``.

    Upstream uses torch bicubic with antialias=True and an explicit output size (interpolate_offset = 0); it
    skips the resize only when the grid is unchanged *and* square. jax.image's antialiased cubic matches it.
    """
    n = pos_embed.shape[1] - 1
    side = int(round(n ** 0.5))
    if (side, side) == tuple(grid_hw):
        return pos_embed
    cls_pe, patch_pe = pos_embed[:, :1], pos_embed[:, 1:].astype(jnp.float32)
    grid = patch_pe.reshape(side, side, -1)
    resized = jax.image.resize(grid, (*grid_hw, grid.shape[-1]), method="cubic", antialias=True)
    resized = resized.reshape(1, grid_hw[0] * grid_hw[1], -1).astype(pos_embed.dtype)
    return jnp.concatenate([cls_pe, resized], axis=1)


def dino_input_tokens(p: dict, cfg: DinoConfig, images: Float[Array, "n h w 3"],
                      patch: int) -> Float[Array, "n t d"]:
    """What the first DINOv2 block reads: [cls, patches] + pos-embed, registers inserted after cls (no pos-embed)."""
    n, h, w, _ = images.shape
    # float32 tokens from a bf16 patch conv too: upstream's concatenation with the float32 cls token promotes.
    x = patchify(p["patch_embed"]["proj"], images, patch).astype(jnp.float32)
    x = jnp.concatenate([jnp.broadcast_to(p["cls_token"].astype(x.dtype), (n, 1, x.shape[-1])), x], axis=1)
    x = x + interpolate_pos_embed(p["pos_embed"], (h // patch, w // patch)).astype(x.dtype)
    regs = jnp.broadcast_to(p["register_tokens"].astype(x.dtype), (n, cfg.num_register_tokens, x.shape[-1]))
    return jnp.concatenate([x[:, :1], regs, x[:, 1:]], axis=1)


def dino_forward(p: dict, cfg: DinoConfig, images: Float[Array, "n h w 3"], patch: int) -> Float[Array, "n hw d"]:
    """DINOv2 ``x_norm_patchtokens`` of normalised images."""
    x = dino_input_tokens(p, cfg, images, patch)

    def body(x, bp):
        with jax.named_scope("dino_block"):
            x, _ = layers.block(bp, x, num_heads=cfg.num_heads, eps=1e-6, core=layers.plain_core())
        return x, None

    x, _ = jax.lax.scan(body, x, p["blocks"])
    x = layers.layer_norm(p["norm"], x, 1e-6).astype(x.dtype)
    return x[:, 1 + cfg.num_register_tokens:]


def patch_embed_params(cfg: ModelConfig, rngs: nnx.Rngs) -> nnx.Module:
    if cfg.patch_embed == "conv":
        return PatchConv(cfg.patch_size, cfg.embed_dim, rngs=rngs)
    return Dino(cfg.dino, cfg.patch_size, rngs=rngs)


def embed_patches(p: dict, cfg: ModelConfig, images: Float[Array, "n h w 3"]) -> Float[Array, "n hw d"]:
    """Patch tokens of normalised images, by whichever patch embed the config names."""
    if cfg.patch_embed == "conv":
        return patchify(p["proj"], images, cfg.patch_size)
    return dino_forward(p, cfg.dino, images, cfg.patch_size)
