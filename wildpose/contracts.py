"""The learned contracts of WildPose, each with a learned and a weight-free implementation.

The tracker keeps, per keyframe, the working-resolution image and whatever per-frame
tensors the operator and the masker computed once in ``encode`` (a dict of tensors,
stacked along a leading keyframe dimension). For each batch of edges it gathers those
dicts by ``ii`` and ``jj`` and calls:

1. ``init_edges`` once when edges are created (e.g. correlation volumes, GRU state, or the
   pair decoder of the motion detector), returning per-edge state (dict of ``[E, ...]``);
2. ``UpdateOperator.update`` every iteration with the current geometry-induced coordinates,
   returning the target flow, its confidence and the damping (:class:`EdgeUpdate`);
3. ``MotionMasker.mask`` with that update, returning ``M_ij`` in [0, 1] (1 = static), which
   multiplies the confidence in BA (paper eq. 4).

All maps are at 1/8 of the working resolution: ``h = H / 8``, ``w = W / 8``. Coordinates are
pixel coordinates of that resolution in frame j (see :mod:`wildpose.geometry.projective`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from torch import Tensor

Features = dict[str, Tensor]


@dataclass
class EdgeUpdate:
    """Output of an update operator for E edges.

    target: [E, h, w, 2] target coordinates in frame j of the pixels of frame i.
    weight: [E, h, w, 2] confidence in [0, 1] per coordinate.
    damping: [E, h, w] non-negative disparity damping; the tracker averages it over the
        edges that leave each keyframe to get the per-keyframe eta of BA.
    upmask: optional [E, 9 * 64, h, w] convex-upsampling logits (learned operator only).
    """

    target: Tensor
    weight: Tensor
    damping: Tensor
    upmask: Tensor | None = None


class UpdateOperator(ABC):
    """Predicts, per edge, where each pixel of frame i lands in frame j, and how sure it is."""

    @abstractmethod
    def encode(self, image: Tensor) -> Features:
        """Per-frame tensors for one keyframe; ``image`` is [3, H, W] float in [0, 1]."""

    @abstractmethod
    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        """Per-edge state [E, ...] for new edges; the inputs are ``encode`` outputs
        (plus the tracker's ``"frame_index"`` and ``"thumb"``) gathered by ii and jj."""

    @abstractmethod
    def update(self, frames_i: Features, frames_j: Features, state: Features, coords: Tensor,
               valid: Tensor) -> tuple[EdgeUpdate, Features]:
        """One refinement given the induced coordinates [E, h, w, 2] and their validity
        [E, h, w]; returns the update and the new per-edge state."""

    def anchor(self, state: Features, which: Tensor) -> Features:
        """Mark the edges where ``which`` [E] (bool) holds as started from verified geometry
        (a revisit placed by keypoints): later updates from the tracker's current, possibly
        drifted, geometry must not trade their correspondences for worse ones. Nothing to
        do by default (a recurrent operator refines from its own state)."""
        return state

    def for_forward_motion(self) -> bool:
        """Switch to this operator's settings for a camera that travels along its optical
        axis, as a car's does. The tracker calls it once, after the warm-up's corners
        have placed its keyframes and before any edge exists; True means the settings
        changed and every frame must be encoded again. Nothing to do by default."""
        return False


@dataclass
class RigidGeometry:
    """What the rigid coordinates of E edges depend on, for a masker that refits depth.

    disps: [E, h, w] the current disparity of each edge's source pixels.
    disp_jacobian: [E, h, w, 2] d coords / d disparity of those pixels at the current poses
        and disparities (the direction and rate at which a pixel's rigid position in frame
        j moves along its epipolar line as its depth changes).
    """

    disps: Tensor
    disp_jacobian: Tensor


class MotionMasker(ABC):
    """Per-edge motion mask M_ij [E, h, w] in [0, 1], 1 = static for the pair (i, j)."""

    uses_geometry: bool = False
    """Whether :meth:`mask` uses its ``geometry`` argument (the caller computes it only then)."""

    def encode(self, image: Tensor) -> Features:
        """Per-frame tensors for one keyframe (none by default)."""
        return {}

    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        """Per-edge state for new edges (none by default)."""
        return {}

    @abstractmethod
    def mask(self, frames_i: Features, frames_j: Features, state: Features, update: EdgeUpdate,
             coords: Tensor, valid: Tensor, geometry: RigidGeometry | None = None) -> Tensor:
        """The mask for the current edges, given the operator's latest update and the rigid
        coordinates [E, h, w, 2] of the current poses and disparities; ``geometry``, where
        the caller has it, says how those coordinates move with the source disparities."""

    def moving(self, frames_i: Features, masks: Tensor) -> Tensor:
        """The masks [E, h, w] as a statement about motion, for the outputs (per-frame static
        probability): by default the masks themselves; a masker may lift cells whose
        residual is no evidence of motion (where the BA must still not trust the flow)."""
        return masks

    def ba_weight(self, masks: Tensor) -> Tensor:
        """The factor [E, h, w] that multiplies the BA confidence, from the masks [E, h, w]
        (by default the masks themselves, as in the paper)."""
        return masks


class DepthPrior(ABC):
    """Metric depth for a frame: initialises new keyframes' disparity and enters BA as the
    prior term (paper eq. 4)."""

    @abstractmethod
    def depth(self, frame_index: int, image: Tensor) -> Tensor | None:
        """Depth [H, W] in metres at the working resolution (0 or non-finite = unknown) for
        input frame ``frame_index`` whose working image is ``image`` [3, H, W] in [0, 1];
        None where the provider has nothing for this frame."""
