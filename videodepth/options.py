"""The depth stage's named choices and the defaults the command line shows.

Only the standard library is imported here, so that ``wp-depth --help`` needs nothing heavy.
"""

from __future__ import annotations

__all__ = ["DEPTH_INITS", "DEFAULT_DEPTH_INIT", "DEPTH_RESOLUTIONS", "DEFAULT_DEPTH_RESOLUTION",
           "DEFAULT_COLMAP_POINTS", "EXPORTS", "MESH_FORMATS"]

# The consistency optimiser's start and prior when no depth-prior folder is given: multi-view
# stereo from all tracked frames, or the pose stage's keyframe disparity.
DEPTH_INITS = ("mvs", "ba")
DEFAULT_DEPTH_INIT = "mvs"
# Resolutions of depth.npz and depth/*.png: the optimiser's (half the working one), the
# working one, or the input frames' pixels.
DEPTH_RESOLUTIONS = ("half", "working", "input")
DEFAULT_DEPTH_RESOLUTION = "half"
# The COLMAP model keeps at most this many fused points, those seen by the most frames first.
DEFAULT_COLMAP_POINTS = 300_000
EXPORTS = ("colmap", "nerfstudio", "exr")
MESH_FORMATS = ("ply", "obj", "glb")
