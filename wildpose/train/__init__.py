"""Training of the learned update operator and motion-mask detector: clips, losses, the
unrolled operator + BA, and the paper's three-stage curriculum (``wp-train``)."""

import importlib

# Each public name and the module that defines it, imported on first use: training needs
# torch, its settings do not, so wp-train --help starts at once.
_HOMES = {
    **dict.fromkeys(("Clip", "ClipFeed", "FolderClips", "RawClip", "SynthClips", "make_clip", "prepare_clip",
                     "sample_frames"), "clips"),
    **dict.fromkeys(("ClipConfig", "GraphConfig", "STAGES", "Stage", "TrainConfig"), "config"),
    **dict.fromkeys(("flow_loss", "iteration_weights", "mask_loss", "pose_loss", "residual_loss"), "losses"),
    **dict.fromkeys(("clip_loss", "train"), "trainer"),
    **dict.fromkeys(("MASK_MODES", "Unrolled", "clip_graph", "unroll"), "unroll"),
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
