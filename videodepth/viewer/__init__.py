"""wp-view: the browser viewer of a run's output folder (viser).

It reads the pose stage's files (``wildpose.io``), colours depth and reads the depth
stage's outputs (``videodepth``), and aligns a ground-truth path with
``wildpose.geometry.alignment``'s Sim(3).
"""
