"""Input and output of the pose estimator: frame sources, calibration, preprocessing to the
working resolution, depth priors from files, and the pose-stage output folder.

Typical use::

    source = open_source("video.mp4", stride=2)          # raises early on < 2 frames
    calib = parse_intrinsics(["500", "500", "320", "240"])
    pre = Preprocessor(calib, source.input_size)          # validates the calibration
    for frame in source:
        image = pre(frame.rgb)                            # [h, w, 3] uint8, pre.intrinsics
    with OutputFolder("out/run1") as tmp:
        write_pose_outputs(tmp, result)                   # result: PoseResult
"""

from .depth_prior import FileDepthPrior, NoDepthPrior, read_depth_file
from .diskmaps import DiskMaps
from .folders import FolderUpdate, OutputFolder
from .frames import Frame, FrameSelection, FrameSource, frames_from_arrays, open_source, read_image
from .intrinsics import Calibration, crop_intrinsics, parse_intrinsics, resize_intrinsics, validate
from .outputs import (
                      PoseResult,
                      plot_trajectory,
                      read_pose_outputs,
                      read_tum,
                      save_json,
                      save_npz,
                      save_png,
                      write_pose_outputs,
                      write_tum,
)
from .preprocess import Crop, Preprocessor, Scale

__all__ = ["Frame", "FrameSelection", "FrameSource", "open_source", "frames_from_arrays",
           "read_image", "Calibration", "parse_intrinsics", "validate", "resize_intrinsics",
           "crop_intrinsics", "Preprocessor", "Scale", "Crop", "FileDepthPrior", "NoDepthPrior",
           "read_depth_file", "OutputFolder", "FolderUpdate", "PoseResult", "write_pose_outputs",
           "read_pose_outputs", "write_tum", "read_tum", "save_npz", "save_png", "save_json",
           "plot_trajectory", "DiskMaps"]
