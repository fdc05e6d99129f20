"""WildPose: camera poses and motion masks from monocular video of dynamic scenes."""

__version__ = "0.1.0"
