"""What the tracker keeps of a frame, shared by its parts and the frontends: the float
image, grey conversions, the per-frame features of both frontend parts with the frame's
thumbnail, and the 1/8-resolution disparity prior and intrinsics."""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..contracts import MotionMasker, UpdateOperator
from ..io.intrinsics import resize_intrinsics

__all__ = ["MAP_FACTOR", "THUMB_FACTOR", "image_tensor", "grey", "grey_u8", "thumbnail", "encode_frame",
           "prior_disparity", "intrinsics_eighth"]

MAP_FACTOR = 8
"""The tracker's maps (disparities, flows, masks) are at working resolution / MAP_FACTOR."""

THUMB_FACTOR = 4
"""Thumbnails (and the motion filter's images) are at working resolution / THUMB_FACTOR."""

PRIOR_MIN_PIXELS = 16
"""A 1/8-res cell of the disparity prior needs more valid depth pixels than this (of 64)."""


def image_tensor(image: np.ndarray) -> Tensor:
    """[3, H, W] float in [0, 1] of an RGB image [H, W, 3] uint8."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255


def grey(image: Tensor) -> Tensor:
    """Grey [H, W] of a [3, H, W] float image (ITU-R BT.601 luma weights, in floating point)."""
    return 0.299 * image[0] + 0.587 * image[1] + 0.114 * image[2]


def grey_u8(image: np.ndarray) -> np.ndarray:
    """Grey [H, W] uint8 of an RGB image [H, W, 3] uint8 by OpenCV's fixed-point BT.601
    conversion. Its rounding differs from :func:`grey` by up to one level: the parts that
    work on OpenCV images (motion filter, corners, sharpness, video-depth flows) use this one."""
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def thumbnail(image: Tensor) -> Tensor:
    """Quarter-resolution grey [H/4, W/4] uint8 of a [3, H, W] float image in [0, 1]: what
    the trajectory filler compares its pose candidates on."""
    return (F.avg_pool2d(grey(image)[None, None], THUMB_FACTOR)[0, 0].clamp(0, 1) * 255 + 0.5).to(torch.uint8)


def encode_frame(operator: UpdateOperator, masker: MotionMasker, image: Tensor,
                 frame_index: int) -> dict[str, Tensor]:
    """Per-frame features of both frontend parts, plus the frame's input index and thumbnail."""
    feats = operator.encode(image)
    feats.update(masker.encode(image))
    feats["frame_index"] = torch.tensor(int(frame_index))
    feats["thumb"] = thumbnail(image)
    return feats


def prior_disparity(depth: Tensor, h: int, w: int) -> Tensor:
    """1/8-res disparity [h, w] from a working-res depth map (0 / non-finite = unknown):
    the mean disparity of each 8x8 block's valid pixels, 0 where a block has too few."""
    d = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth))
    inv = torch.where(d > 0, 1.0 / d.clamp(min=1e-6), torch.zeros_like(d))
    f = MAP_FACTOR
    blocks_inv = inv[: h * f, : w * f].reshape(h, f, w, f)
    cnt = (blocks_inv > 0).float().sum((1, 3))
    return torch.where(cnt > PRIOR_MIN_PIXELS, blocks_inv.sum((1, 3)) / cnt.clamp(min=1), torch.zeros(h, w))


def intrinsics_eighth(intrinsics: Tensor) -> Tensor:
    """Intrinsics [4] of the 1/8-resolution maps (pixel-centre rule), in the input's dtype."""
    return resize_intrinsics(intrinsics, 1 / MAP_FACTOR)
