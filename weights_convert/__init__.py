"""Torch StreamVGGT checkpoints (.pth / state dict / safetensors) -> evict3r_jax params -> orbax directory."""

from weights_convert.convert import ConversionError, ConversionReport, convert_state_dict, load_torch_state_dict
from weights_convert.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["ConversionError", "ConversionReport", "convert_state_dict", "load_torch_state_dict",
           "save_checkpoint", "load_checkpoint"]
