"""wp-view: the browser viewer of a run's output folder (viser).

It sits above ``eval`` in the layering (wildpose < videodepth < eval < wpview): it reads
the pose stage's files (``wildpose.io``), colours depth and reads the exports
(``videodepth``) and aligns a ground truth with ``eval.metrics.trajectory``'s Sim(3).
"""
