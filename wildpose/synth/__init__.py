"""Synthetic dynamic scenes with exact ground truth (depth, poses, ids, masks, flow)."""

from wildpose.synth.config import PhotometricConfig, SceneConfig
from wildpose.synth.sequence import SynthSequence, generate

__all__ = ["PhotometricConfig", "SceneConfig", "SynthSequence", "generate"]
