"""Training of the learned update operator and motion-mask detector: clips, losses, the
unrolled operator + BA, and the paper's three-stage curriculum (``wp-train``)."""

from .clips import Clip, ClipConfig, ClipFeed, FolderClips, RawClip, SynthClips, make_clip, prepare_clip, sample_frames
from .losses import flow_loss, iteration_weights, mask_loss, pose_loss, residual_loss
from .trainer import STAGES, Stage, TrainConfig, clip_loss, train
from .unroll import MASK_MODES, GraphConfig, Unrolled, clip_graph, unroll

__all__ = ["Clip", "ClipConfig", "ClipFeed", "make_clip", "FolderClips", "RawClip", "SynthClips", "prepare_clip",
           "sample_frames", "flow_loss", "iteration_weights", "mask_loss", "pose_loss",
           "residual_loss", "STAGES", "Stage", "TrainConfig", "clip_loss", "train",
           "MASK_MODES", "GraphConfig", "Unrolled", "clip_graph", "unroll"]
