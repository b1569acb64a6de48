"""The key table: every torch state-dict key of StreamVGGT and where it goes in the JAX params tree.

A rule is (torch key regex, target path template, layout). Target paths are '/'-separated and may use the
regex's named groups; a ``layer`` group indexes the leading axis of stacked (scanned) block parameters.
Layouts say how a torch tensor becomes the JAX leaf:
  copy            same shape
  linear          torch (out, in)            -> (in, out)
  conv            torch OIHW                 -> HWIO
  conv_transpose  torch IOHW (ConvTranspose) -> (kh, kw, in, out)
Every key of the real checkpoint (1797, the track head's 394 included) has a rule; a key whose target leaf the
config lacks (e.g. ``track_head.*`` for a config with ``with_track_head=False``) is refused as unmapped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Rule:
    pattern: str
    target: str
    layout: str

    def match(self, key: str):
        return re.fullmatch(self.pattern, key)


# Parts of one transformer block, relative to the block prefix.
_BLOCK_PARTS = [
    (r"norm(?P<n>[12])\.weight", "norm{n}/scale", "copy"),
    (r"norm(?P<n>[12])\.bias", "norm{n}/bias", "copy"),
    (r"attn\.(?P<m>qkv|proj)\.weight", "attn/{m}/kernel", "linear"),
    (r"attn\.(?P<m>qkv|proj)\.bias", "attn/{m}/bias", "copy"),
    (r"attn\.(?P<m>q_norm|k_norm)\.weight", "attn/{m}/scale", "copy"),
    (r"attn\.(?P<m>q_norm|k_norm)\.bias", "attn/{m}/bias", "copy"),
    (r"ls(?P<n>[12])\.gamma", "ls{n}/gamma", "copy"),
    (r"mlp\.(?P<m>fc[12])\.weight", "mlp/{m}/kernel", "linear"),
    (r"mlp\.(?P<m>fc[12])\.bias", "mlp/{m}/bias", "copy"),
]

_STACKED_BLOCKS = [
    (r"aggregator\.frame_blocks", "aggregator/frame_blocks"),
    (r"aggregator\.global_blocks", "aggregator/global_blocks"),
    (r"aggregator\.patch_embed\.blocks", "aggregator/patch_embed/blocks"),
]


def _dpt_rules(head: str) -> list[Rule]:
    h = re.escape(head)
    return [
        Rule(rf"{h}\.norm\.weight", f"{head}/norm/scale", "copy"),
        Rule(rf"{h}\.norm\.bias", f"{head}/norm/bias", "copy"),
        Rule(rf"{h}\.projects\.(?P<i>[0-3])\.weight", f"{head}/projects/{{i}}/kernel", "conv"),
        Rule(rf"{h}\.projects\.(?P<i>[0-3])\.bias", f"{head}/projects/{{i}}/bias", "copy"),
        Rule(rf"{h}\.resize_layers\.(?P<i>[01])\.weight", f"{head}/resize_{{i}}/kernel", "conv_transpose"),
        Rule(rf"{h}\.resize_layers\.(?P<i>[013])\.bias", f"{head}/resize_{{i}}/bias", "copy"),
        Rule(rf"{h}\.resize_layers\.3\.weight", f"{head}/resize_3/kernel", "conv"),
        Rule(rf"{h}\.scratch\.(?P<m>layer[1-4]_rn|output_conv1)\.weight", f"{head}/scratch/{{m}}/kernel", "conv"),
        Rule(rf"{h}\.scratch\.output_conv1\.bias", f"{head}/scratch/output_conv1/bias", "copy"),
        Rule(rf"{h}\.scratch\.output_conv2\.(?P<i>[02])\.weight", f"{head}/scratch/output_conv2_{{i}}/kernel",
             "conv"),
        Rule(rf"{h}\.scratch\.output_conv2\.(?P<i>[02])\.bias", f"{head}/scratch/output_conv2_{{i}}/bias", "copy"),
        Rule(rf"{h}\.scratch\.(?P<m>refinenet[1-4]\.(?:out_conv|resConfUnit[12]\.conv[12]))\.weight",
             f"{head}/scratch/{{m}}/kernel", "conv"),
        Rule(rf"{h}\.scratch\.(?P<m>refinenet[1-4]\.(?:out_conv|resConfUnit[12]\.conv[12]))\.bias",
             f"{head}/scratch/{{m}}/bias", "copy"),
    ]


# Parts of the tracker's attention blocks (torch nn.MultiheadAttention packs q, k, v in in_proj_weight).
_TRACK_BLOCK_PARTS = [
    (r"(?P<m>norm1|norm2|norm_context)\.weight", "{m}/scale", "copy"),
    (r"(?P<m>norm1|norm2|norm_context)\.bias", "{m}/bias", "copy"),
    (r"(?P<a>attn|cross_attn)\.in_proj_weight", "{a}/in_proj/kernel", "linear"),
    (r"(?P<a>attn|cross_attn)\.in_proj_bias", "{a}/in_proj/bias", "copy"),
    (r"(?P<a>attn|cross_attn)\.out_proj\.weight", "{a}/out_proj/kernel", "linear"),
    (r"(?P<a>attn|cross_attn)\.out_proj\.bias", "{a}/out_proj/bias", "copy"),
    (r"mlp\.(?P<m>fc[12])\.weight", "mlp/{m}/kernel", "linear"),
    (r"mlp\.(?P<m>fc[12])\.bias", "mlp/{m}/bias", "copy"),
]

_T = r"track_head\.tracker"
_U = r"track_head\.tracker\.updateformer"
_TRACK_RULES = [
    *_dpt_rules("track_head.feature_extractor"),  # a DPT without output_conv2 (its rules then match nothing)
    Rule(rf"{_T}\.query_ref_token", "track_head/tracker/query_ref_token", "copy"),
    Rule(rf"{_T}\.(?P<m>corr_mlp\.fc[12])\.weight", "track_head/tracker/{m}/kernel", "linear"),
    Rule(rf"{_T}\.(?P<m>corr_mlp\.fc[12])\.bias", "track_head/tracker/{m}/bias", "copy"),
    Rule(rf"{_T}\.(?P<m>fmap_norm|ffeat_norm)\.weight", "track_head/tracker/{m}/scale", "copy"),
    Rule(rf"{_T}\.(?P<m>fmap_norm|ffeat_norm)\.bias", "track_head/tracker/{m}/bias", "copy"),
    # upstream Sequential(Linear[, GELU]): the Linear is item 0.
    Rule(rf"{_T}\.(?P<m>ffeat_updater|vis_predictor|conf_predictor)\.0\.weight", "track_head/tracker/{m}/kernel",
         "linear"),
    Rule(rf"{_T}\.(?P<m>ffeat_updater|vis_predictor|conf_predictor)\.0\.bias", "track_head/tracker/{m}/bias",
         "copy"),
    Rule(rf"{_U}\.virual_tracks", "track_head/tracker/updateformer/virual_tracks", "copy"),
    Rule(rf"{_U}\.(?P<m>input_norm|output_norm)\.weight", "track_head/tracker/updateformer/{m}/scale", "copy"),
    Rule(rf"{_U}\.(?P<m>input_norm|output_norm)\.bias", "track_head/tracker/updateformer/{m}/bias", "copy"),
    Rule(rf"{_U}\.(?P<m>input_transform|flow_head)\.weight", "track_head/tracker/updateformer/{m}/kernel",
         "linear"),
    Rule(rf"{_U}\.(?P<m>input_transform|flow_head)\.bias", "track_head/tracker/updateformer/{m}/bias", "copy"),
    *[Rule(rf"{_U}\.(?P<f>{family})\.(?P<layer>\d+)\.{part}", f"track_head/tracker/updateformer/{{f}}/{target}",
           layout)
      for family in ("time_blocks", "space_virtual_blocks", "space_point2virtual_blocks",
                     "space_virtual2point_blocks")
      for part, target, layout in _TRACK_BLOCK_PARTS],
]


RULES: list[Rule] = [
    Rule(r"aggregator\.(?P<m>camera_token|register_token)", "aggregator/{m}", "copy"),
    Rule(r"aggregator\.patch_embed\.(?P<m>cls_token|pos_embed|register_tokens|mask_token)",
         "aggregator/patch_embed/{m}", "copy"),
    Rule(r"aggregator\.patch_embed\.patch_embed\.proj\.weight", "aggregator/patch_embed/patch_embed/proj/kernel",
         "conv"),
    Rule(r"aggregator\.patch_embed\.patch_embed\.proj\.bias", "aggregator/patch_embed/patch_embed/proj/bias",
         "copy"),
    Rule(r"aggregator\.patch_embed\.norm\.weight", "aggregator/patch_embed/norm/scale", "copy"),
    Rule(r"aggregator\.patch_embed\.norm\.bias", "aggregator/patch_embed/norm/bias", "copy"),
    # The plain conv patch embed (patch_embed="conv").
    Rule(r"aggregator\.patch_embed\.proj\.weight", "aggregator/patch_embed/proj/kernel", "conv"),
    Rule(r"aggregator\.patch_embed\.proj\.bias", "aggregator/patch_embed/proj/bias", "copy"),
    *[Rule(rf"{src}\.(?P<layer>\d+)\.{part}", f"{dst}/{target}", layout)
      for src, dst in _STACKED_BLOCKS for part, target, layout in _BLOCK_PARTS],
    # The camera trunk keeps one parameter set per block (heads/camera.py says why): the block index is a path key.
    *[Rule(rf"camera_head\.trunk\.(?P<block>\d+)\.{part}", f"camera_head/trunk/{{block}}/{target}", layout)
      for part, target, layout in _BLOCK_PARTS],
    Rule(r"camera_head\.empty_pose_tokens", "camera_head/empty_pose_tokens", "copy"),
    Rule(r"camera_head\.(?P<m>token_norm|trunk_norm)\.weight", "camera_head/{m}/scale", "copy"),
    Rule(r"camera_head\.(?P<m>token_norm|trunk_norm)\.bias", "camera_head/{m}/bias", "copy"),
    Rule(r"camera_head\.(?P<m>embed_pose|pose_branch\.fc[12])\.weight", "camera_head/{m}/kernel", "linear"),
    Rule(r"camera_head\.(?P<m>embed_pose|pose_branch\.fc[12])\.bias", "camera_head/{m}/bias", "copy"),
    # upstream Sequential(SiLU, Linear): the Linear is item 1.
    Rule(r"camera_head\.poseLN_modulation\.1\.weight", "camera_head/poseLN_modulation/kernel", "linear"),
    Rule(r"camera_head\.poseLN_modulation\.1\.bias", "camera_head/poseLN_modulation/bias", "copy"),
    *_dpt_rules("depth_head"),
    *_dpt_rules("point_head"),
    *_TRACK_RULES,
]


def to_jax_layout(x: np.ndarray, layout: str) -> np.ndarray:
    if layout == "copy":
        return x
    if layout == "linear":
        return x.T
    if layout == "conv":
        return x.transpose(2, 3, 1, 0)
    if layout == "conv_transpose":
        return x.transpose(2, 3, 0, 1)
    raise ValueError(layout)


def torch_shape(jax_shape: tuple[int, ...], layout: str) -> tuple[int, ...]:
    """The torch shape a rule expects, given the JAX leaf shape (inverse of ``to_jax_layout``)."""
    s = tuple(jax_shape)
    if layout == "copy":
        return s
    if layout == "linear":
        return s[::-1]
    if layout == "conv":
        return (s[3], s[2], s[0], s[1])
    if layout == "conv_transpose":
        return (s[2], s[3], s[0], s[1])
    raise ValueError(layout)


def resolve(key: str) -> tuple[Rule, str, int | None] | None:
    """(rule, target path with dots turned into '/', stacked layer index or None) for a torch key."""
    for rule in RULES:
        m = rule.match(key)
        if m:
            groups = m.groupdict()
            layer = groups.pop("layer", None)
            target = rule.target.format(**groups).replace(".", "/")
            return rule, target, None if layer is None else int(layer)
    return None
