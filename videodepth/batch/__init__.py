"""Many videos through wp-depth or wp-pose on a Ray cluster (``wp-batch``): one task per
video, resumable from the bookkeeping file ``DIR/manifest.jsonl``.

The batch runner sits at the videodepth layer, the lowest one that reaches both stages
(wp-pose from wildpose below it, wp-depth here); wp-eval, above it, runs its sequences
through the same runner. Ray is optional (``pip install 'wildpose[batch]'``) and imported
only by :mod:`videodepth.batch.runner`.
"""
