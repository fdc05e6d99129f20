"""The trainable WildPose networks in one module, with the parameter names of the public
release (its state dict outside ``feature_extractor``, kept as data in
``keys/wildpose_v0.json``).

Top-level names: ``fnet`` (flow adapter) and ``cnet`` (context adapter, :mod:`.adapters`),
``update`` (DROID-SLAM's ``UpdateModule``, :mod:`.update`) and
``motion_mask_detector.dpt`` (:mod:`.mask_head`). The frozen MASt3R backbone is a separate
module (:mod:`.mast3r`); the release stores it in the same file as ``feature_extractor``
(see :mod:`.checkpoint`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from torch import nn

from .adapters import FeatureAdapter
from .mask_head import MaskHeadConfig, MotionMaskDetector
from .mast3r import MASt3RConfig
from .update import UpdateConfig, UpdateModule

__all__ = ["WildPoseConfig", "WildPoseNet"]


@dataclass
class WildPoseConfig:
    """Sizes of backbone and trainable networks; defaults are the published models."""

    backbone: MASt3RConfig = field(default_factory=MASt3RConfig)
    update: UpdateConfig = field(default_factory=UpdateConfig)
    mask: MaskHeadConfig = field(default_factory=MaskHeadConfig)
    adapter_dim: int = 256
    """Working channels of both adapters."""
    fmap_dim: int = 128
    """Channels of the correlation features (flow adapter output)."""

    @classmethod
    def tiny(cls) -> "WildPoseConfig":
        """A small configuration with the full structure, for tests and smoke runs."""
        bb = MASt3RConfig.tiny()
        return cls(backbone=bb, update=UpdateConfig.tiny(), mask=MaskHeadConfig.tiny(bb.dec_depth),
                   adapter_dim=16, fmap_dim=16)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WildPoseConfig":
        mask = dict(d["mask"])
        mask["levels"] = tuple(mask["levels"])
        mask["reassemble_dims"] = tuple(mask["reassemble_dims"])
        rest = {k: v for k, v in d.items() if k not in ("backbone", "update", "mask")}
        return cls(backbone=MASt3RConfig(**d["backbone"]), update=UpdateConfig(**d["update"]),
                   mask=MaskHeadConfig(**mask), **rest)


class WildPoseNet(nn.Module):
    """Adapters, update operator and motion-mask head (everything but the backbone)."""

    def __init__(self, config: WildPoseConfig | None = None):
        super().__init__()
        cfg = self.config = config or WildPoseConfig()
        enc = cfg.backbone.enc_dim
        self.fnet = FeatureAdapter(enc, cfg.adapter_dim, cfg.fmap_dim, norm="instance")
        self.cnet = FeatureAdapter(
            enc, cfg.adapter_dim, cfg.update.hidden_dim + cfg.update.context_dim, norm="none")
        self.update = UpdateModule(cfg.update)
        dims = [enc] + [cfg.backbone.dec_dim] * cfg.backbone.dec_depth
        self.motion_mask_detector = MotionMaskDetector(tuple(dims[lv] for lv in cfg.mask.levels),
                                                       cfg.mask)
