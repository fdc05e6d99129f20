"""The learned networks of WildPose in plain PyTorch (no CUDA extensions).

- :mod:`.mast3r`: frozen MASt3R backbone (ViT-L encoder, two-stream CroCo decoder, 2-D RoPE),
  loading the published MASt3R checkpoint strictly;
- :mod:`.adapters`, :mod:`.corr`, :mod:`.update`, :mod:`.mask_head`: the trainable parts
  (flow / context adapters, correlation pyramid, ConvGRU update operator, motion-mask head),
  gathered in :class:`.model.WildPoseNet` with the parameter names of the public release
  (``wildpose_v0.pth``);
- :mod:`.checkpoint`: reading, checking, remapping and writing checkpoints.
"""

from .checkpoint import (
                         MAST3R_KEY_MAP,
                         PRE_RELEASE_KEY_MAP,
                         CheckpointMismatchError,
                         LoadReport,
                         WildPoseCheckpoint,
                         load_mast3r_backbone,
                         load_weights,
                         load_wildpose_checkpoint,
                         load_wildpose_net,
                         read_checkpoint,
                         save_checkpoint,
)
from .mast3r import MASt3RBackbone, MASt3RConfig
from .model import WildPoseConfig, WildPoseNet
from .update import convex_upsample

__all__ = ["MASt3RBackbone", "MASt3RConfig", "WildPoseConfig", "WildPoseNet", "convex_upsample",
           "MAST3R_KEY_MAP", "PRE_RELEASE_KEY_MAP", "CheckpointMismatchError", "LoadReport",
           "WildPoseCheckpoint", "load_mast3r_backbone", "load_weights", "load_wildpose_checkpoint",
           "load_wildpose_net", "read_checkpoint", "save_checkpoint"]
