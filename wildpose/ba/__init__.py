"""Differentiable dense bundle adjustment (poses + 1/8-res disparities, Schur complement)."""

from .intrinsics import IntrinsicsBAConfig, IntrinsicsPosterior
from .robust import robust_weights
from .solver import BAConfig, CalibratedBA, bundle_adjust, bundle_adjust_intrinsics

__all__ = ["BAConfig", "bundle_adjust", "bundle_adjust_intrinsics", "CalibratedBA", "IntrinsicsBAConfig",
           "IntrinsicsPosterior", "robust_weights"]
