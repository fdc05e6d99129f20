"""Sparse two-view placement of a new keyframe: the starting point of its dense refinement.

Dense flow refined from the induced flow (the weight-free operator) converges only when the
starting pose is in the right basin. A handheld camera turns by up to ~15 degrees between
frames (hololens-000) and a car moves more than a metre (KITTI), far beyond what a
constant-velocity guess predicts. So corners of the newest keyframe are tracked into the new
one (pyramidal Lucas-Kanade, forward-backward checked), lifted to 3-D with that keyframe's
current disparity, and the new pose is solved by PnP with RANSAC. Unlike an essential
matrix this stays determined under pure rotation and keeps the map's scale. Corners and LK
work on the weak, smooth textures where descriptor matching finds too few keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TwoViewConfig", "TwoView", "KeyframeLocator"]


@dataclass
class TwoViewConfig:
    """Settings of :class:`KeyframeLocator`."""

    corners: int = 600
    """Shi-Tomasi corners per keyframe."""
    corner_quality: float = 0.001
    """Corner threshold relative to the strongest corner (low: keep weak texture)."""
    min_distance: int = 9
    """Minimum spacing of corners (working-res pixels), so they cover the image."""
    levels: int = 4
    """Pyramid levels of LK: motions up to about 2^levels x its 21-pixel window."""
    fb_px: float = 1.0
    """Forward-backward error (pixels) above which a track is dropped."""
    ransac_px: float = 3.0
    """PnP RANSAC inlier threshold (working-resolution pixels); loose, because the lifted
    corners carry the keyframe's 1/8-resolution disparity."""
    min_inliers: int = 30
    """Fewer inliers than this: no estimate (the tracker falls back to constant velocity)."""
    min_inlier_ratio: float = 0.3
    """Fewer than this fraction of the tracked corners agreeing: no estimate."""


@dataclass
class TwoView:
    """One frame for sparse placement: grey image [H, W] uint8 and its corners [n, 2] (x, y)."""

    gray: np.ndarray
    corners: np.ndarray


class KeyframeLocator:
    """Pose of a new frame relative to a keyframe of known disparity, from tracked corners.

    Args:
        intrinsics: (fx, fy, cx, cy) at the working resolution.
    """

    def __init__(self, intrinsics, config: TwoViewConfig | None = None):
        self.cfg = config or TwoViewConfig()
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])

    def describe(self, image: np.ndarray) -> TwoView:
        """A working-resolution RGB uint8 frame [H, W, 3], ready to be either end."""
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        c = cv2.goodFeaturesToTrack(gray, self.cfg.corners, self.cfg.corner_quality,
                                    self.cfg.min_distance)
        return TwoView(gray, np.zeros((0, 2), np.float32) if c is None else c.reshape(-1, 2))

    def _track(self, a: TwoView, b: TwoView) -> tuple[np.ndarray, np.ndarray]:
        """Corners of a [n, 2] and where they are in b [n, 2], for the tracks that pass both ways."""
        lk = dict(winSize=(21, 21), maxLevel=self.cfg.levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p0 = a.corners.reshape(-1, 1, 2)
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(a.gray, b.gray, p0, None, **lk)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(b.gray, a.gray, p1, None, **lk)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        keep = (ok1.ravel() == 1) & (ok2.ravel() == 1) & (fb < self.cfg.fb_px)
        return p0.reshape(-1, 2)[keep], p1.reshape(-1, 2)[keep]

    def locate(self, a: TwoView, disp_a: np.ndarray, b: TwoView) -> tuple[np.ndarray, np.ndarray] | None:
        """Motion (R [3, 3], t [3]) from frame a's camera to frame b's, ``x_b = R x_a + t``,
        in the units of ``disp_a`` ([h, w] disparity of frame a at 1/8 resolution).

        None when the tracks do not determine it (too few, or too few agreeing: a textureless,
        blurred or mostly moving view).
        """
        cfg = self.cfg
        if len(a.corners) < cfg.min_inliers:
            return None
        pa, pb = self._track(a, b)
        if len(pa) < cfg.min_inliers:
            return None
        # Bilinear disparity at the corners (1/8-res pixel centres at integer coordinates).
        h, w = disp_a.shape
        q = (pa + 0.5) / 8 - 0.5
        d = cv2.remap(disp_a.astype(np.float32), q[:, 0].reshape(1, -1).astype(np.float32),
                      q[:, 1].reshape(1, -1).astype(np.float32), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE).ravel()
        ok = d > 1e-6
        if ok.sum() < cfg.min_inliers:
            return None
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        rays = np.stack([(pa[ok, 0] - cx) / fx, (pa[ok, 1] - cy) / fy, np.ones(int(ok.sum()))], 1)
        X = rays / d[ok, None]
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            X, pb[ok].astype(np.float64), self.K, None, iterationsCount=200,
            reprojectionError=cfg.ransac_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not found or inl is None or len(inl) < max(cfg.min_inliers, cfg.min_inlier_ratio * ok.sum()):
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], pb[ok][inl].astype(np.float64), self.K, None, rvec, tvec)
        return cv2.Rodrigues(rvec)[0], tvec.reshape(3)
