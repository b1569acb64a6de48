"""Static model configuration: every size the upstream constructors take, plus presets.

Configs are frozen dataclasses so they can be static arguments of `jax.jit`. The field names follow the
upstream constructor arguments (``Aggregator``, ``DinoVisionTransformer``, ``CameraHead``, ``DPTHead``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

# DINOv2-with-registers sizes as built by the upstream vit_small/base/large/giant2 factories.
DINO_SIZES = {
    "s": dict(embed_dim=384, depth=12, num_heads=6),
    "b": dict(embed_dim=768, depth=12, num_heads=12),
    "l": dict(embed_dim=1024, depth=24, num_heads=16),
    "g": dict(embed_dim=1536, depth=40, num_heads=24),
}


@dataclass(frozen=True)
class DinoConfig:
    """A DINOv2 encoder with registers (upstream ``DinoVisionTransformer``).

    Attributes:
      embed_dim, depth, num_heads, mlp_ratio: transformer sizes.
      num_register_tokens: DINO register tokens (they get no positional embedding).
      img_size: training resolution; the positional-embedding grid is ``img_size // patch_size`` square.
    """

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    img_size: int = 518

    @staticmethod
    def preset(size: str, **overrides) -> "DinoConfig":
        return DinoConfig(**{**DINO_SIZES[size], **overrides})


@dataclass(frozen=True)
class TrackConfig:
    """The track head (upstream ``TrackHead``: a DPT feature extractor and ``BaseTrackerPredictor``).

    Attributes:
      features: feature-map channels (the DPT ``features`` and the tracker's ``latent_dim``).
      out_channels, layers: the feature extractor's DPT ``out_channels`` and ``intermediate_layer_idx``.
      iterations: refinement iterations (``TrackHead.iters``).
      stride: the tracker's coordinate stride (the feature maps are at half resolution).
      corr_levels, corr_radius: correlation pyramid levels (2x2 average pooling each) and window radius.
      hidden_size, depth, num_heads, mlp_ratio, num_virtual_tracks: the EfficientUpdateFormer (``depth`` time
        blocks, each followed by a space block through the virtual tracks).
      max_scale: the flow scale of the tracker's flow features.
    """

    features: int = 128
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    layers: tuple[int, int, int, int] = (4, 11, 17, 23)
    iterations: int = 4
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384
    depth: int = 6
    num_heads: int = 8
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64
    max_scale: float = 518.0

    @property
    def transformer_dim(self) -> int:
        """flow embedding (features + 4) + correlation features + track features."""
        return 3 * self.features + 4


@dataclass(frozen=True)
class ModelConfig:
    """StreamVGGT architecture.

    Attributes:
      patch_size: pixels per patch side (images must be multiples of it).
      embed_dim, depth, num_heads, mlp_ratio: the aggregator's frame/global blocks (``depth`` pairs).
      num_register_tokens: aggregator register tokens per frame (camera token + registers = special tokens).
      patch_embed: ``"dinov2"`` (then ``dino`` is used; its embed_dim must equal ``embed_dim``) or ``"conv"``.
      rope_freq: 2D RoPE base frequency.
      camera_trunk_depth, camera_num_heads, camera_mlp_ratio, camera_iterations: the camera head.
      dpt_features, dpt_out_channels, dpt_layers: the DPT heads (``dpt_layers`` = intermediate_layer_idx).
      with_track_head: whether the model has the track head (``track`` gives its sizes); checkpoints of an
        architecture without it carry no ``track_head.*`` keys.
    """

    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    patch_embed: str = "dinov2"
    dino: DinoConfig | None = DinoConfig()
    rope_freq: float = 100.0
    camera_trunk_depth: int = 4
    camera_num_heads: int = 16
    camera_mlp_ratio: float = 4.0
    camera_iterations: int = 4
    dpt_features: int = 256
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    dpt_layers: tuple[int, int, int, int] = (4, 11, 17, 23)
    with_track_head: bool = True
    track: TrackConfig = TrackConfig()

    def __post_init__(self):
        if isinstance(self.track, dict):  # a config read back from JSON (checkpoint metadata)
            fields = {k: tuple(v) if isinstance(v, list) else v for k, v in self.track.items()}
            object.__setattr__(self, "track", TrackConfig(**fields))
        if self.patch_embed not in ("dinov2", "conv"):
            raise ValueError(f"patch_embed must be 'dinov2' or 'conv', got {self.patch_embed!r}")
        if self.patch_embed == "dinov2":
            if self.dino is None:
                raise ValueError("patch_embed='dinov2' needs a DinoConfig")
            if self.dino.embed_dim != self.embed_dim:
                raise ValueError(f"DINO embed_dim {self.dino.embed_dim} != aggregator embed_dim {self.embed_dim}")
        if self.embed_dim % self.num_heads or (self.embed_dim // self.num_heads) % 4:
            raise ValueError("aggregator head_dim must be an integer divisible by 4 (2D RoPE)")
        if any(not 0 <= i < self.depth for i in self.dpt_layers):
            raise ValueError(f"dpt_layers {self.dpt_layers} out of range for depth {self.depth}")
        if self.with_track_head:
            t = self.track
            if any(not 0 <= i < self.depth for i in t.layers):
                raise ValueError(f"track.layers {t.layers} out of range for depth {self.depth}")
            if t.hidden_size % t.num_heads or t.features % 4:
                raise ValueError("track.hidden_size must be a multiple of track.num_heads and track.features of 4")

    @property
    def num_special_tokens(self) -> int:
        """Camera token + registers; the patch tokens of a frame start at this index."""
        return 1 + self.num_register_tokens

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    def tokens_per_frame(self, height: int, width: int) -> int:
        check_image_size(self, height, width)
        return self.num_special_tokens + (height // self.patch_size) * (width // self.patch_size)

    @property
    def collected_layers(self) -> tuple[int, ...]:
        """Aggregator layers whose outputs the heads read (DPT levels, the last layer for the camera and the
        track head's feature-extractor levels)."""
        track = set(self.track.layers) if self.with_track_head else set()
        return tuple(sorted(set(self.dpt_layers) | {self.depth - 1} | track))

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


def check_image_size(cfg: ModelConfig, height: int, width: int) -> None:
    if height % cfg.patch_size or width % cfg.patch_size or height <= 0 or width <= 0:
        raise ValueError(f"image size {height}x{width} (HxW) must be positive multiples of {cfg.patch_size}")


def streamvggt_1b() -> ModelConfig:
    """The released StreamVGGT checkpoint (lch01/StreamVGGT ``checkpoints.pth``): 1,256,537,516 parameters."""
    return ModelConfig()


def tiny() -> ModelConfig:
    """A seconds-to-compile random-init preset with a conv patch embed (tests, notebooks, the example run)."""
    return ModelConfig(
        embed_dim=32, depth=4, num_heads=2, patch_embed="conv", dino=None,
        camera_trunk_depth=2, camera_num_heads=2,
        dpt_features=16, dpt_out_channels=(8, 16, 32, 32), dpt_layers=(0, 1, 2, 3), with_track_head=False,
    )


def tiny_dino() -> ModelConfig:
    """A tiny preset with a real DINOv2-register encoder (5x5 positional grid, interpolated at other sizes)."""
    return ModelConfig(
        embed_dim=48, depth=3, num_heads=2, patch_embed="dinov2",
        dino=DinoConfig(embed_dim=48, depth=2, num_heads=2, img_size=70),
        camera_trunk_depth=2, camera_num_heads=2,
        dpt_features=16, dpt_out_channels=(8, 16, 24, 24), dpt_layers=(0, 1, 1, 2), with_track_head=False,
    )


def tiny_track() -> ModelConfig:
    """``tiny`` with a small track head (3 correlation levels, so images from 56x56 up work)."""
    return tiny().replace(with_track_head=True, track=TrackConfig(
        features=16, out_channels=(8, 16, 32, 32), layers=(0, 1, 2, 3), corr_levels=3, hidden_size=32, depth=2,
        num_heads=2, num_virtual_tracks=8))


def mid() -> ModelConfig:
    """A mid-size random-init preset for CPU benchmarks at 518x392 (DINOv2-S width, reduced depth)."""
    return ModelConfig(
        embed_dim=384, depth=8, num_heads=6, patch_embed="dinov2",
        dino=DinoConfig(embed_dim=384, depth=4, num_heads=6),
        camera_trunk_depth=2, camera_num_heads=6,
        dpt_features=64, dpt_out_channels=(48, 96, 192, 192), dpt_layers=(1, 3, 5, 7), with_track_head=False,
    )


PRESETS = {"streamvggt_1b": streamvggt_1b, "tiny": tiny, "tiny_dino": tiny_dino, "tiny_track": tiny_track,
           "mid": mid}


def small() -> ModelConfig:
    """The preset trained on generated scenes and shipped in the package (``evict3r_jax.pretrained``):
    1.4M parameters, conv patch embed, trained at 112x84 (see README, Training)."""
    return ModelConfig(
        embed_dim=64, depth=4, num_heads=4, patch_embed="conv", dino=None,
        camera_trunk_depth=2, camera_num_heads=4,
        dpt_features=32, dpt_out_channels=(16, 32, 64, 64), dpt_layers=(0, 1, 2, 3), with_track_head=False,
    )


def small_track() -> ModelConfig:
    """``small`` with a small track head (sizes near ``tiny_track``'s): the shipped ``small_scenes_track`` weights
    are the shipped ``small`` weights plus a track head trained on generated scenes with the rest frozen."""
    return small().replace(with_track_head=True, track=TrackConfig(
        features=32, out_channels=(16, 32, 64, 64), layers=(0, 1, 2, 3), corr_levels=3, hidden_size=64, depth=2,
        num_heads=4, num_virtual_tracks=16))


def small_dino() -> ModelConfig:
    """``small`` with a one-block DINOv2 patch embed instead of the plain conv. The conv gives the aggregator's
    tokens no position of their own (RoPE steers where attention looks, but moves no position into the values),
    which may be why the shipped model never learned to compare two frames' views; the DINOv2 encoder adds an
    absolute position embedding, as the real model's has. In the runs tried so far it did not change that
    (README, Training); ``train.grow`` starts it from ``small`` weights."""
    return small().replace(patch_embed="dinov2", dino=DinoConfig(embed_dim=64, depth=1, num_heads=4, img_size=112))


PRESETS["small"] = small
PRESETS["small_track"] = small_track
PRESETS["small_dino"] = small_dino


def preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
