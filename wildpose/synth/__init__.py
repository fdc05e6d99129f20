"""Synthetic dynamic scenes with exact ground truth (depth, poses, ids, masks, flow).

    >>> from wildpose.synth import SceneConfig, generate
    >>> seq = generate(SceneConfig(motion="orbital", dynamic=3, frames=120, seed=7))
    >>> flow, occluded, moved = seq.flow(0, 5)

See :class:`SceneConfig` for every option, :func:`composite` for real backgrounds and
:func:`write_tum` for the on-disk layout.
"""

import importlib

# Each public name and the module that defines it, imported on first use: the generator
# needs torch and OpenCV, its config does not, so wp-synth --help starts at once. (No
# module is named like a name exported here: importing it would shadow the name.)
_HOMES = {"composite": "compositing", "load_posed_rgbd": "compositing", "PhotometricConfig": "config",
          "SceneConfig": "config", "SynthSequence": "sequence", "generate": "sequence",
          "write_tum": "writer"}

__all__ = ["PhotometricConfig", "SceneConfig", "SynthSequence", "composite", "generate",
           "load_posed_rgbd", "write_tum"]


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
