"""Benchmark dataset loaders, one module per on-disk layout, behind one registry.

>>> seq = load("bonn", "/data/bonn", "balloon")          # doctest: +SKIP
>>> for rgb in seq.frames(): ...                           # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

from eval.datasets import bonn, deepvideomvs, kitti, scannet, sevenscenes, sintel, tum, wildslam
from eval.datasets.base import Sequence, attach_masks
from wildpose.errors import InputError

__all__ = ["DATASETS", "Sequence", "attach_masks", "canonical_dataset", "list_sequences", "load"]

DATASETS = {
    "tum": tum, "bonn": bonn, "sintel": sintel, "7scenes": sevenscenes, "scannet": scannet,
    "wildslam": wildslam, "kitti": kitti, "deepvideomvs": deepvideomvs,
}
_ALIASES = {"hololens": "deepvideomvs", "sevenscenes": "7scenes", "7-scenes": "7scenes",
            "wild_slam_mocap": "wildslam", "wild-slam": "wildslam", "tum_rgbd": "tum"}


def canonical_dataset(name: str) -> str:
    """Registry key of a dataset name or alias (``hololens`` -> ``deepvideomvs``)."""
    key = _ALIASES.get(name.lower(), name.lower())
    if key not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; known: {sorted(DATASETS) + sorted(_ALIASES)}")
    return key


def load(name: str, root: str | Path, sequence: str, **options) -> Sequence:
    """Load ``sequence`` of dataset ``name`` from ``root`` (loader options passed through)."""
    return DATASETS[canonical_dataset(name)].load(Path(root), sequence, **options)


def list_sequences(name: str, root: str | Path) -> list[str]:
    """Sequence ids of dataset ``name`` present under ``root``."""
    return DATASETS[canonical_dataset(name)].list_sequences(Path(root))
