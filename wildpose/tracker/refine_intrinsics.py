"""The intrinsics as variables of the tracker's global BAs (unknown intrinsics).

Every global BA moves the focal length (and, when asked, the principal point) with the poses
and disparities; the new value is written into the keyframe store's intrinsics in place, so
the frontend, the loop closure, the filler and the two-view placement all use it from then
on. A step where the video does not constrain it keeps it (see
:func:`~wildpose.ba.intrinsics.solve_with_intrinsics`).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from torch import Tensor

from ..ba import IntrinsicsBAConfig, IntrinsicsPosterior
from ..frontend.features import MAP_FACTOR
from ..io.intrinsics import resize_intrinsics
from .keyframes import KeyframeStore

__all__ = ["IntrinsicsRefiner"]

log = logging.getLogger(__name__)


class IntrinsicsRefiner:
    """Holds the intrinsics' estimate during tracking.

    Args:
        store: the keyframe store, whose 1/8-resolution ``intrinsics`` it updates in place.
        locator: the two-view locator (or None), whose camera matrix follows.
        config: how the BA treats the intrinsics variables.
    """

    def __init__(self, store: KeyframeStore, locator, config: IntrinsicsBAConfig):
        self.store, self.locator, self.cfg = store, locator, config
        self.start = store.intrinsics.clone()
        self.posterior: IntrinsicsPosterior | None = None
        self.updates = 0  # global-BA steps that moved the focal length
        self.held = 0  # steps that held it (not constrained)
        self.held_forward = False  # the latest global BA kept it: the camera travels forward

    @property
    def intrinsics8(self) -> Tensor:
        return self.store.intrinsics

    def update(self, intrinsics8: Tensor, posterior: IntrinsicsPosterior | None) -> None:
        """Adopt the BA's intrinsics [4] (1/8 resolution) and its posterior."""
        self.store.intrinsics.copy_(intrinsics8.to(self.store.intrinsics.dtype))
        self.posterior = posterior
        if posterior is not None:
            if bool(posterior.held[0]):
                self.held += 1
            else:
                self.updates += 1
        if self.locator is not None:
            fx, fy, cx, cy = (float(v) for v in self.working())
            self.locator.K[:] = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])

    def working(self) -> np.ndarray:
        """The estimate [4] at the working resolution."""
        return resize_intrinsics(self.store.intrinsics.double().numpy(), MAP_FACTOR)

    def constrained(self) -> bool:
        """Whether the last global BA's step found the focal length constrained."""
        return self.posterior is not None and not bool(self.posterior.held[0])

    def summary(self) -> dict:
        """The estimate at the working resolution, the focal length's relative standard
        deviation and principal point's (working pixels), and how many steps moved it."""
        post = self.posterior
        std = [math.inf] * self.cfg.variables if post is None else post.std.double().tolist()
        if self.held_forward:
            log.warning("the camera travels along its optical axis, which barely constrains the focal "
                        "length: it stays at its start; give --intrinsics or --fov-hint for a better one")
        elif not self.constrained():
            log.warning("the video does not constrain the focal length (degenerate motion: no "
                        "rotation, or too short a clip): it stays at its start value; give "
                        "--intrinsics or --fov-hint for a better one")
        return {
            "intrinsics": self.working().tolist(),
            "start": resize_intrinsics(self.start.double().numpy(), MAP_FACTOR).tolist(),
            "focal_std": float(std[0]),
            "principal_point_std": [float(s) * MAP_FACTOR for s in std[1:3]] or None,
            "constrained": self.constrained() and not self.held_forward,
            "held_forward": self.held_forward,
            "refined_steps": self.updates,
            "held_steps": self.held,
            "information": None if post is None else post.information.double().tolist(),
        }

