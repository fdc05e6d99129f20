"""Differentiable dense bundle adjustment (poses + 1/8-res disparities, Schur complement)."""

from .robust import robust_weights
from .solver import BAConfig, bundle_adjust

__all__ = ["BAConfig", "bundle_adjust", "robust_weights"]
