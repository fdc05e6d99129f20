"""Synthetic dynamic scenes with exact ground truth (depth, poses, ids, masks, flow).

    >>> from wildpose.synth import SceneConfig, generate
    >>> seq = generate(SceneConfig(motion="orbital", dynamic=3, frames=120, seed=7))
    >>> flow, occluded, moved = seq.flow(0, 5)

See :class:`SceneConfig` for every option, :func:`composite` for real backgrounds and
:func:`write_tum` for the on-disk layout.
"""

from wildpose.synth.composite import composite, load_posed_rgbd
from wildpose.synth.config import PhotometricConfig, SceneConfig
from wildpose.synth.sequence import SynthSequence, generate
from wildpose.synth.writer import write_tum

__all__ = ["PhotometricConfig", "SceneConfig", "SynthSequence", "composite", "generate",
           "load_posed_rgbd", "write_tum"]
