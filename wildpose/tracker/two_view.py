"""Sparse two-view placement of a new keyframe: the starting point of its dense refinement.

Dense flow refined from the induced flow (the weight-free operator) converges only when the
starting pose is in the right basin. A handheld camera can turn by about 15 degrees between
keyframes and a car move more than a metre, far beyond what a constant-velocity guess
predicts. So corners of the newest keyframe are tracked into the new
one (pyramidal Lucas-Kanade, forward-backward checked), lifted to 3-D with that keyframe's
current disparity, and the new pose is solved by PnP with RANSAC. Unlike an essential
matrix this stays determined under pure rotation and keeps the map's scale. Corners and LK
work on the weak, smooth textures where descriptor matching finds too few keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..frontend.features import grey_u8

__all__ = ["TwoViewConfig", "TwoView", "Keypoints", "CornerChain", "KeyframeLocator", "sample_cells",
           "WarmupGeometry"]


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
    static_min: float = 0.5
    """Corners on cells whose static probability is below this are left out of a
    placement that is given the masks (:meth:`KeyframeLocator.locate`)."""
    hypotheses: int = 8
    """Warm-up geometries tried (all corners, then random halves): the one placing the most
    corners in every view wins."""
    agree_px: float = 2.0
    """Reprojection error (working-resolution pixels) within which a corner agrees with a
    warm-up geometry."""
    min_parallax_deg: float = 1.0
    """Median triangulation angle below which the warm-up's two-view geometry is
    undetermined (mostly rotation): the warm-up then starts from constant velocity."""
    loop_keypoints: int = 1500
    """ORB keypoints per keyframe for recognising revisits (0: loop edges start from the
    current poses alone)."""
    loop_ratio: float = 0.8
    """Lowe's ratio test on the ORB matches of a revisit."""
    loop_min_inliers: int = 40
    """PnP inliers that confirm a revisit (unrelated views reach far fewer)."""


@dataclass
class WarmupGeometry:
    """Starting geometry of the warm-up keyframes from their tracked corners.

    w2c: [m, 4, 4] world-to-camera of the first m keyframes (those that enough corners
    reach; m >= 3), world = the first keyframe's camera, scaled so that the median depth of
    the triangulated corners in the first keyframe is 1.
    disparity: [m] median inverse depth of the triangulated corners in each of them.
    """

    w2c: np.ndarray
    disparity: np.ndarray


@dataclass
class Keypoints:
    """ORB keypoints [m, 2] (x, y, working resolution) and their descriptors [m, 32] uint8."""

    points: np.ndarray
    descriptors: np.ndarray


@dataclass
class TwoView:
    """One frame for sparse placement: grey image [H, W] uint8, its corners [n, 2] (x, y)
    for tracking, and its ORB keypoints for recognising it after a long gap (None when
    switched off)."""

    gray: np.ndarray
    corners: np.ndarray
    keypoints: Keypoints | None = None


@dataclass
class CornerChain:
    """The first view's corners followed through the later views, one view at a time
    (consecutive LK, checked both ways): per view, the positions [n, 2] and which corners
    [n] survived every step up to it."""

    views: list[TwoView]
    tracks: list[np.ndarray]
    alive: list[np.ndarray]

    @property
    def reach(self) -> int:
        """Corners of the first view still tracked into the newest one."""
        return int(self.alive[-1].sum())


def sample_cells(cells: np.ndarray, points: np.ndarray, nearest: bool = False) -> np.ndarray:
    """Values [n] of a 1/8-resolution map ``cells`` [h, w] at working-resolution pixels
    ``points`` [n, 2] (x, y): bilinear (cell centres at integer 1/8-res coordinates), or the
    nearest cell; the border cells continue outward."""
    q = ((points + 0.5) / 8 - 0.5).astype(np.float32).reshape(1, -1, 2)
    if len(points) == 0:
        return np.zeros(0, np.float32)
    return cv2.remap(cells.astype(np.float32), q[..., 0], q[..., 1],
                     cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).ravel()


class KeyframeLocator:
    """Pose of a new frame relative to a keyframe of known disparity, from tracked corners.

    Args:
        intrinsics: (fx, fy, cx, cy) at the working resolution.
    """

    def __init__(self, intrinsics, config: TwoViewConfig | None = None):
        self.cfg = config or TwoViewConfig()
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        n = self.cfg.loop_keypoints
        self._orb = cv2.ORB_create(n) if n > 0 else None
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def describe(self, image: np.ndarray) -> TwoView:
        """A working-resolution RGB uint8 frame [H, W, 3], ready to be either end."""
        gray = grey_u8(image)
        c = cv2.goodFeaturesToTrack(gray, self.cfg.corners, self.cfg.corner_quality,
                                    self.cfg.min_distance)
        keypoints = None
        if self._orb is not None:
            kp, desc = self._orb.detectAndCompute(gray, None)
            if desc is not None:
                keypoints = Keypoints(np.float32([k.pt for k in kp]).reshape(-1, 2), desc)
        return TwoView(gray, np.zeros((0, 2), np.float32) if c is None else c.reshape(-1, 2),
                       keypoints)

    def _track(self, a: TwoView, b: TwoView) -> tuple[np.ndarray, np.ndarray]:
        """Corners of a [n, 2] and where they are in b [n, 2], for the tracks that pass both ways."""
        p1, ok = self._follow(a.gray, b.gray, a.corners)
        return a.corners.reshape(-1, 2)[ok], p1[ok]

    def locate(self, a: TwoView, disp_a: np.ndarray, b: TwoView,
               static_a: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """Motion (R [3, 3], t [3]) from frame a's camera to frame b's, ``x_b = R x_a + t``,
        in the units of ``disp_a`` ([h, w] disparity of frame a at 1/8 resolution).
        ``static_a`` ([h, w] static probability of frame a's cells, optional): only the
        corners on cells of at least ``static_min`` take part.

        None when the tracks do not determine it (too few, or too few agreeing: a textureless,
        blurred or mostly moving view).
        """
        cfg = self.cfg
        if len(a.corners) < cfg.min_inliers:
            return None
        pa, pb = self._track(a, b)
        if static_a is not None:
            keep = sample_cells(static_a, pa, nearest=True) >= cfg.static_min
            pa, pb = pa[keep], pb[keep]
        return self._lift_and_pnp(pa, disp_a, pb, cfg.min_inliers)

    def relocate(self, a: Keypoints, disp_a: np.ndarray, b: Keypoints) -> tuple[np.ndarray, np.ndarray] | None:
        """Like :meth:`locate`, for views far apart in time (a revisit): ORB matches with
        the ratio test instead of tracks, at least ``loop_min_inliers`` PnP inliers."""
        cfg = self.cfg
        if min(len(a.points), len(b.points)) < cfg.loop_min_inliers:
            return None
        good = [m[0] for m in self._matcher.knnMatch(a.descriptors, b.descriptors, k=2)
                if len(m) == 2 and m[0].distance < cfg.loop_ratio * m[1].distance]
        if len(good) < cfg.loop_min_inliers:
            return None
        pa = a.points[[m.queryIdx for m in good]]
        pb = b.points[[m.trainIdx for m in good]]
        return self._lift_and_pnp(pa, disp_a, pb, cfg.loop_min_inliers)

    def _lift_and_pnp(self, pa, disp_a, pb, min_inliers):
        """Pose of b from pixels pa [n, 2] of a (lifted with ``disp_a``) seen at pb [n, 2]."""
        if len(pa) < min_inliers:
            return None
        d = sample_cells(disp_a, pa)
        ok = d > 1e-6
        if ok.sum() < min_inliers:
            return None
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        rays = np.stack([(pa[ok, 0] - cx) / fx, (pa[ok, 1] - cy) / fy, np.ones(int(ok.sum()))], 1)
        pose = self._pnp(rays / d[ok, None], pb[ok], min_inliers)
        return None if pose is None else (pose[:3, :3], pose[:3, 3])

    def chain(self, view: TwoView) -> CornerChain:
        """A :class:`CornerChain` starting at ``view``."""
        corners = view.corners.astype(np.float32)
        return CornerChain([view], [corners], [np.ones(len(corners), bool)])

    def extend(self, chain: CornerChain, view: TwoView) -> None:
        """Follow ``chain``'s corners into the next view (in place)."""
        if len(chain.tracks[-1]):
            nxt, ok = self._follow(chain.views[-1].gray, view.gray, chain.tracks[-1])
        else:
            nxt, ok = chain.tracks[-1], np.zeros(0, bool)
        chain.views.append(view)
        chain.tracks.append(nxt)
        chain.alive.append(chain.alive[-1] & ok)

    def initialize(self, chain: CornerChain) -> WarmupGeometry | None:
        """Relative poses of the warm-up keyframes (``chain``'s views, in order) without
        any map.

        The essential matrix between the first view and the furthest one that enough of
        the chain's corners reach gives two poses and the triangulated corners; PnP places
        the views in between, which also decide which corners are static
        (:meth:`_multi_view`). None when the corners do not determine it (too few, fewer
        than three views, or too little parallax: a camera that mostly turns).
        """
        cfg = self.cfg
        views, tracks, alive = chain.views, chain.tracks, chain.alive
        if len(views) < 3 or len(views[0].corners) < cfg.min_inliers:
            return None
        # The furthest view has the most parallax; nearer ones are tried when its geometry
        # is undetermined. At least one view in between checks the two ends' geometry.
        for m in (k for k in range(len(views) - 1, 1, -1) if alive[k].sum() >= cfg.min_inliers):
            found = self._multi_view(tracks[: m + 1], np.flatnonzero(alive[m]))
            if found is not None:
                break
        else:
            return None
        w2c, X = found
        # Scale: median depth 1 in the first view.
        s = 1.0 / np.median(X[:, 2])
        w2c[:, :3, 3] *= s
        X = X * s
        disparity = np.array([1.0 / np.median((X @ M[:3, :3].T + M[:3, 3])[:, 2]) for M in w2c])
        return WarmupGeometry(w2c, disparity)

    def _multi_view(self, tracks: list[np.ndarray], idx: np.ndarray):
        """Poses [m, 4, 4] and triangulated corners of views whose corner positions are
        ``tracks`` (each [n, 2]), from the corners ``idx``; None when undetermined.

        The corners of a moving object can form the largest set that agrees with one
        epipolar geometry of the two ends, so hypotheses from random halves of the corners
        compete on how many corners they place in every view; the winner's corners then
        re-estimate the geometry until all agree.
        """
        cfg = self.cfg
        rng = np.random.default_rng(0)
        best, best_score = None, 0
        for h in range(cfg.hypotheses):
            sub = idx if h == 0 else np.sort(rng.choice(idx, len(idx) // 2, replace=False))
            geo = self._two_view_then_pnp([t[sub] for t in tracks])
            if geo is None:
                continue
            agree = self._agreement(geo[0], [t[idx] for t in tracks])
            if agree.sum() > best_score:
                best, best_score = agree, int(agree.sum())
        if best is None or best_score < 2 * cfg.min_inliers:
            return None
        idx = idx[best]
        for _ in range(5):
            geo = self._two_view_then_pnp([t[idx] for t in tracks])
            if geo is None:
                return None
            w2c, X, inliers = geo
            if inliers.all() or inliers.sum() < 2 * cfg.min_inliers:
                break
            idx = idx[inliers]
        return w2c, X

    def _agreement(self, w2c: np.ndarray, tracks: list[np.ndarray]) -> np.ndarray:
        """Which corners [n] (positions ``tracks``, each [n, 2]), triangulated from the first
        and last views, reproject within ``agree_px`` of their track in every view."""
        X = self._triangulate_all(tracks[0], tracks[-1], w2c[-1])
        ok = np.isfinite(X).all(1)
        for M, p in zip(w2c, tracks):
            z = X @ M[:3, :3].T + M[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                proj = z[:, :2] / z[:, 2:] * np.diag(self.K)[:2] + self.K[:2, 2]
                ok &= (z[:, 2] > 0) & (np.linalg.norm(proj - p, axis=1) < self.cfg.agree_px)
        return ok

    def _triangulate_all(self, p0: np.ndarray, p1: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Points [n, 3] in camera 0 from pixels in camera 0 and in camera 1 (w2c M [4, 4])."""
        P0 = self.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
        Xh = cv2.triangulatePoints(P0, self.K @ M[:3], p0.T.astype(np.float64), p1.T.astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            return (Xh[:3] / Xh[3]).T

    def _two_view_then_pnp(self, tracks: list[np.ndarray]):
        """Poses [m, 4, 4] of the views whose corner positions are ``tracks`` (each [n, 2],
        same corners), the triangulated corners [n', 3] and which of the n corners every
        view agreed with; None when undetermined."""
        cfg = self.cfg
        p0, pm = tracks[0], tracks[-1]
        E, inl = cv2.findEssentialMat(p0, pm, self.K, cv2.RANSAC, 0.999, 1.0)
        if E is None or E.shape != (3, 3) or inl is None or inl.sum() < cfg.min_inliers:
            return None
        _, R, t, inl2 = cv2.recoverPose(E, p0, pm, self.K, mask=inl.copy())
        good = inl2.ravel() > 0
        if good.sum() < cfg.min_inliers or good.sum() < cfg.min_inlier_ratio * len(p0):
            return None
        tri = self._triangulate(p0[good], pm[good], R, t.ravel())
        if tri is None:
            return None
        X, keep = tri
        used = np.flatnonzero(good)[keep]
        agree = np.zeros(len(p0), bool)
        agree[used] = True
        w2c = np.tile(np.eye(4), (len(tracks), 1, 1))
        w2c[-1, :3, :3], w2c[-1, :3, 3] = R, t.ravel()
        for k in range(1, len(tracks) - 1):
            pose = self._pnp(X, tracks[k][used])
            if pose is None:
                return None
            w2c[k] = pose
            z = X @ pose[:3, :3].T + pose[:3, 3]
            proj = z[:, :2] / z[:, 2:] * np.diag(self.K)[:2] + self.K[:2, 2]
            err = np.linalg.norm(proj - tracks[k][used], axis=1)
            # The tracks' own noise sets the scale (LK is sub-pixel on sharp views).
            agree[used] &= (z[:, 2] > 0) & (err < max(1.0, 3.0 * np.median(err)))
        return w2c, X[agree[used]], agree

    def _follow(self, a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points [n, 2] of grey image a tracked into b, and which tracks passed both ways."""
        lk = dict(winSize=(21, 21), maxLevel=self.cfg.levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p0 = pts.reshape(-1, 1, 2)
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, **lk)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, **lk)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        return p1.reshape(-1, 2), (ok1.ravel() == 1) & (ok2.ravel() == 1) & (fb < self.cfg.fb_px)

    def _triangulate(self, p0, p1, R, t):
        """Points [n, 3] in camera 0 (x_1 = R x_0 + t) with the keep mask, or None when the
        parallax is too small."""
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, t
        X = self._triangulate_all(p0, p1, M)
        z0, z1 = X[:, 2], (X @ R.T + t)[:, 2]
        keep = (z0 > 0) & (z1 > 0)
        if keep.sum() < self.cfg.min_inliers:
            return None
        c1 = -R.T @ t  # camera 1's centre in camera 0
        r0, r1 = X[keep], X[keep] - c1
        cos = (r0 * r1).sum(1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1))
        if np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))) < self.cfg.min_parallax_deg:
            return None
        return X[keep], keep

    def _pnp(self, X: np.ndarray, p: np.ndarray, min_inliers: int | None = None) -> np.ndarray | None:
        """World-to-camera [4, 4] of a view seeing points X [n, 3] at pixels p [n, 2]."""
        cfg = self.cfg
        min_inliers = cfg.min_inliers if min_inliers is None else min_inliers
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            X, p.astype(np.float64), self.K, None, iterationsCount=200,
            reprojectionError=cfg.ransac_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not found or inl is None or len(inl) < max(min_inliers, cfg.min_inlier_ratio * len(X)):
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], p[inl].astype(np.float64), self.K, None, rvec, tvec)
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        return M
