"""The focal length's start for unknown intrinsics, from corners tracked over the first frames.

Corners of the first frame are followed through the next ones (the tracker's pyramidal LK,
checked both ways); views where they have moved enough apart make a small multi-view
problem. For each focal length of a sweep over the field of view, a sparse BA (poses, and an
inverse depth per corner along its ray in the first view) explains the tracks, and its
robust reprojection cost scores that focal length: a wrong one bends the rays so that no
rigid motion fits them. The best candidate is then refined with the focal length (and, when
asked, the principal point) free, whose posterior variance says whether the views constrain
it. Unlike a fundamental-matrix self-calibration this stays determined for a rotating camera.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from .two_view import KeyframeLocator, TwoViewConfig

__all__ = ["StartConfig", "FocalStart", "focal_for_fov", "fov_for_focal", "CornerViews", "estimate_start"]

log = logging.getLogger(__name__)


@dataclass
class StartConfig:
    """Settings of :func:`estimate_start`."""

    fov_range_deg: tuple[float, float] = (30.0, 120.0)
    """Horizontal fields of view the sweep covers."""
    steps: int = 8
    """Focal lengths of the sweep (log-spaced over ``fov_range_deg``)."""
    max_frames: int = 90
    """Frames read, at most, to collect the views."""
    max_views: int = 6
    """Views in the multi-view problem, at most (the first frame included)."""
    min_step: float = 0.03
    """Median corner motion, as a fraction of the image width, that makes the next view."""
    min_tracks: int = 40
    """Corners tracked into every view, at least; a view that fewer reach ends the set."""
    max_points: int = 300
    """Corners used, at most (evenly subsampled)."""
    sweep_iters: int = 15
    """Levenberg-Marquardt iterations per candidate of the sweep."""
    refine_iters: int = 50
    """Levenberg-Marquardt iterations of the refinement with the focal length free."""
    loss_px: float = 1.0
    """Scale (working-resolution pixels) of the robust (soft L1) loss on reprojection errors."""
    epipolar_px: float = 1.0
    """Corners off the epipolar geometry (a RANSAC fundamental matrix of the first view and
    each other view, within this many working-resolution pixels) in any view are dropped
    before the sweep: they are on moving objects. Not applied when fewer than
    ``min_tracks`` would remain."""
    trim_rounds: int = 2
    """Rounds that drop the corners the best fit does not explain (moving objects, tracks
    that drifted or jumped) and run the sweep and refinement again on the rest."""
    trim_factor: float = 3.0
    """A corner is dropped when its largest reprojection error exceeds this multiple of
    the median corner's ..."""
    trim_min_px: float = 2.0
    """... or this many working-resolution pixels, whichever is larger."""
    jackknife_grid: int = 3
    """The focal length's standard deviation is the larger of the Gauss-Newton one and a
    jackknife's that leaves out the corners of one cell of this grid at a time (0: the
    Gauss-Newton one alone, which takes the corners' errors as independent)."""
    max_std: float = 0.1
    """Relative standard deviation of the refined focal length above which the views do not
    constrain it: the start is then the hint (or the default field of view)."""
    default_fov_deg: float = 60.0
    """The start's field of view when the views do not constrain it and no hint is given."""


@dataclass
class FocalStart:
    """The start: intrinsics [4] at the working resolution, the focal length's relative
    standard deviation (inf when not estimated), whether the video constrained it, how it
    was found ("sweep", "hint" or "default") and the number of views and corners used."""

    intrinsics: np.ndarray
    focal_std: float
    constrained: bool
    method: str
    views: int = 0
    corners: int = 0


def focal_for_fov(fov_deg: float, width: float) -> float:
    """Focal length (pixels) of a horizontal field of view over ``width`` pixels."""
    return width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


def fov_for_focal(focal: float, width: float) -> float:
    """Horizontal field of view (degrees) of a focal length over ``width`` pixels."""
    return math.degrees(2.0 * math.atan(width / (2.0 * focal)))


class CornerViews:
    """Collects frames whose tracked corners moved ``min_step`` apart, one frame at a time."""

    def __init__(self, config: StartConfig | None = None, two_view: TwoViewConfig | None = None):
        self.cfg = config or StartConfig()
        # The focal length does not enter the tracking; the locator is used only for its LK.
        self.locator = KeyframeLocator((1.0, 1.0, 0.0, 0.0), replace(two_view or TwoViewConfig(), loop_keypoints=0))
        self.chain = None
        self.selected: list[int] = []  # chain positions of the views
        self.frames = 0
        self.full = False

    def add(self, image: np.ndarray) -> bool:
        """Follow the corners into a working-resolution RGB frame; False once no more are needed."""
        if self.full:
            return False
        self.frames += 1
        view = self.locator.describe(image)
        if self.chain is None:
            self.chain = self.locator.chain(view)
            self.selected = [0]
            return True
        chain, cfg = self.chain, self.cfg
        self.locator.extend(chain, view)
        if chain.reach < cfg.min_tracks:
            self.full = True
            return False
        last = chain.tracks[self.selected[-1]]
        alive = chain.alive[-1]
        step = np.median(np.linalg.norm(chain.tracks[-1][alive] - last[alive], axis=1))
        if step >= cfg.min_step * view.gray.shape[1]:
            self.selected.append(len(chain.views) - 1)
        self.full = len(self.selected) >= cfg.max_views or self.frames >= cfg.max_frames
        return not self.full

    def tracks(self) -> np.ndarray:
        """[m, n, 2] positions of the corners alive in every selected view."""
        if self.chain is None or len(self.selected) < 2:
            return np.zeros((len(self.selected), 0, 2))
        last = self.selected[-1]
        alive = np.flatnonzero(self.chain.alive[last])
        if len(alive) > self.cfg.max_points:
            alive = alive[np.linspace(0, len(alive) - 1, self.cfg.max_points).astype(int)]
        return np.stack([self.chain.tracks[k][alive] for k in self.selected]).astype(np.float64)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b by torch's matmul (its thread setting) rather than numpy's BLAS, whose threads
    spin for products this small."""
    return (torch.from_numpy(np.ascontiguousarray(a)) @ torch.from_numpy(np.ascontiguousarray(b))).numpy()


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R [3, 3] minimising sum |b - R a|^2 over unit vectors a, b [n, 3]."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


class _TrackBA:
    """Sparse BA of tracks [m, n, 2] by Levenberg-Marquardt with Huber weights: views 1..m-1
    (rotation, translation), an inverse depth per corner along its ray in view 0, and
    optionally the log focal length and the principal point; view 0 is the world. The
    inverse depths are eliminated by the Schur complement (one per corner: a diagonal
    block); the scale gauge is fixed by a mean inverse depth of 1 after every step."""

    def __init__(self, tracks: np.ndarray, loss_px: float):
        self.obs = tracks
        self.m, self.n = tracks.shape[:2]
        self.loss = loss_px

    def _project(self, R, t, rho, K):
        fx, fy, cx, cy = K
        p0 = self.obs[0]
        rays = np.stack([(p0[:, 0] - cx) / fx, (p0[:, 1] - cy) / fy, np.ones(self.n)], 1)
        RB = np.einsum("kab,nb->kna", R, rays)  # [m-1, n, 3]
        X = RB + t[:, None, :] * rho[None, :, None]
        z = np.maximum(X[..., 2], 1e-3)
        proj = np.stack([fx * X[..., 0] / z + cx, fy * X[..., 1] / z + cy], -1)
        return rays, RB, X, z, proj - self.obs[1:]

    def _cost(self, r):
        a = np.linalg.norm(r, axis=-1)
        c = self.loss
        return float(np.where(a <= c, 0.5 * a ** 2, c * (a - 0.5 * c)).sum())

    def solve(self, R, t, rho, K, free_k: int = 0, iters: int = 30):
        """Optimise from rotations R [m-1, 3, 3], translations t [m-1, 3], inverse depths
        rho [n] and intrinsics K [4]; returns (cost, R, t, rho, K, info) with info the
        reduced information matrix of (poses, intrinsics variables) at the end."""
        m1, n = self.m - 1, self.n
        P = 6 * m1 + free_k
        lam = 1e-3
        state = (R, t, rho, np.array(K, dtype=np.float64))
        res = self._project(R, t, rho, state[3])
        cost = self._cost(res[-1])
        info = None
        for _ in range(iters):
            R, t, rho, K = state
            rays, RB, X, z, r = res
            fx, fy = K[0], K[1]
            a = np.linalg.norm(r, axis=-1)
            w = np.where(a <= self.loss, 1.0, self.loss / np.maximum(a, 1e-12))  # [m1, n]
            # d (u, v) / d X: [m1, n, 2, 3]
            iz = 1.0 / z
            x, y = X[..., 0] * iz, X[..., 1] * iz
            dP = np.zeros((m1, n, 2, 3))
            dP[..., 0, 0], dP[..., 0, 2] = fx * iz, -fx * x * iz
            dP[..., 1, 1], dP[..., 1, 2] = fy * iz, -fy * y * iz
            Jc = np.zeros((m1, n, 2, P))
            skew = np.zeros((m1, n, 3, 3))  # -[RB]x: d X / d phi for R <- exp(phi) R
            skew[..., 0, 1], skew[..., 0, 2] = RB[..., 2], -RB[..., 1]
            skew[..., 1, 0], skew[..., 1, 2] = -RB[..., 2], RB[..., 0]
            skew[..., 2, 0], skew[..., 2, 1] = RB[..., 1], -RB[..., 0]
            for k in range(m1):
                Jc[k, :, :, 6 * k: 6 * k + 3] = dP[k] @ skew[k]
                Jc[k, :, :, 6 * k + 3: 6 * k + 6] = dP[k] * rho[:, None, None]
            if free_k:
                db = np.concatenate([-rays[:, :2], np.zeros((n, 1))], 1)
                dX = np.einsum("kab,nb->kna", R, db)
                Jc[..., 6 * m1] = np.einsum("knca,kna->knc", dP, dX) + np.stack([fx * x, fy * y], -1)
                if free_k > 1:
                    for c in range(2):
                        dX = -R[:, :, c][:, None, :] / K[c]
                        Jc[..., 6 * m1 + 1 + c] = np.einsum("knca,kna->knc", dP, np.broadcast_to(dX, X.shape))
                        Jc[..., c, 6 * m1 + 1 + c] += 1.0
            Jr = np.einsum("knca,ka->knc", dP, t)  # d / d rho [m1, n, 2]
            wJc = Jc * w[..., None, None]
            flat, wflat = Jc.reshape(-1, P), wJc.reshape(-1, P)
            Hcc = _mm(wflat.T, flat)
            Hcr = (wJc * Jr[..., None]).sum((0, 2)).T
            wJr = Jr * w[..., None]
            Hrr = (wJr * Jr).sum((0, 2))
            gc = -_mm(wflat.T, r.reshape(-1, 1))[:, 0]
            gr = -(wJr * r).sum((0, 2))
            Hrr_d = Hrr + 1e-9
            info = Hcc - _mm(Hcr / Hrr_d, Hcr.T)
            improved = False
            for _ in range(6):
                Hr = Hrr * (1 + lam) + 1e-9
                S = Hcc + lam * np.diag(np.diag(Hcc)) + 1e-12 * np.eye(P) - _mm(Hcr / Hr, Hcr.T)
                try:
                    dc = np.linalg.solve(S, gc - Hcr @ (gr / Hr))
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                dr = (gr - Hcr.T @ dc) / Hr
                cand = self._update(state, dc, dr, free_k)
                cres = self._project(*cand)
                ccost = self._cost(cres[-1])
                if ccost < cost:
                    state, res, cost, improved = cand, cres, ccost, True
                    lam = max(lam / 10, 1e-7)
                    break
                lam *= 10
            if not improved or cost < 1e-12:
                break
        R, t, rho, K = state
        return cost, R, t, rho, K, info

    def _update(self, state, dc, dr, free_k):
        R, t, rho, K = state
        m1 = self.m - 1
        d = dc[: 6 * m1].reshape(m1, 6)
        R = np.stack([cv2.Rodrigues(d[k, :3])[0] @ R[k] for k in range(m1)])
        t = t + d[:, 3:]
        rho = np.maximum(rho + dr, 1e-4)
        s = rho.mean()
        rho, t = rho / s, t * s  # the scale gauge: mean inverse depth 1
        K = K.copy()
        if free_k:
            K[:2] = K[:2] * np.exp(dc[6 * m1])
            if free_k > 1:
                K[2:] = K[2:] + dc[6 * m1 + 1: 6 * m1 + 3]
        return R, t, rho, K

    def starts(self, K: np.ndarray) -> list[np.ndarray]:
        """Initial parameters for intrinsics K: rotations from the rays alone (Kabsch, no
        translation), and, where the essential matrix of the first and last views is
        determined, its translation spread over the views with triangulated depths."""
        fx, fy, cx, cy = K
        m1, n = self.m - 1, self.n

        def bearings(p):
            b = np.stack([(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy, np.ones(len(p))], 1)
            return b / np.linalg.norm(b, axis=1, keepdims=True)

        b0 = bearings(self.obs[0])
        R0 = np.stack([_kabsch(b0, bearings(self.obs[k])) for k in range(1, self.m)])
        out = [(R0, np.zeros((m1, 3)), np.ones(n))]
        Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        p0, pm = self.obs[0], self.obs[-1]
        E, inl = cv2.findEssentialMat(p0, pm, Km, cv2.RANSAC, 0.999, 1.0)
        if E is None or E.shape != (3, 3):
            return out
        _, R, t, _ = cv2.recoverPose(E, p0, pm, Km, mask=inl)
        P0 = Km @ np.hstack([np.eye(3), np.zeros((3, 1))])
        Xh = cv2.triangulatePoints(P0, Km @ np.hstack([R, t]), p0.T, pm.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = Xh[2] / Xh[3]
        good = np.isfinite(z) & (z > 0)
        if good.sum() < n / 2:
            return out
        scale = np.median(z[good])
        rho = np.where(good, scale / np.where(good, z, 1.0), 1.0)
        frac = np.arange(1, self.m) / m1
        trans = frac[:, None] * t.ravel()[None] / scale
        Re = R0.copy()
        Re[-1] = R
        out.append((Re, trans, np.clip(rho, 0.05, 20.0)))
        return out


def _sweep_and_refine(ba: _TrackBA, candidates: np.ndarray, K_of, free_k: int, cfg: StartConfig):
    """The sweep's best candidate (each from every start of :meth:`_TrackBA.starts`), then
    refined with ``free_k`` intrinsics variables free: ``_TrackBA.solve``'s result."""
    best = None
    for f in candidates:
        for R, t, rho in ba.starts(K_of(f)):
            found = ba.solve(R, t, rho, K_of(f), iters=cfg.sweep_iters)
            if best is None or found[0] < best[0]:
                best = found
    return ba.solve(*best[1:5], free_k=free_k, iters=cfg.refine_iters)


def _epipolar_inliers(tracks: np.ndarray, px: float) -> np.ndarray:
    """[n] bool: the corners of tracks [m, n, 2] that a RANSAC fundamental matrix of view 0
    and view k keeps, for every k (focal-length free, so it screens before the sweep)."""
    keep = np.ones(tracks.shape[1], bool)
    for k in range(1, tracks.shape[0]):
        F, inliers = cv2.findFundamentalMat(tracks[0], tracks[k], cv2.FM_RANSAC, px, 0.999)
        if F is not None and inliers is not None:
            keep &= inliers.ravel().astype(bool)
    return keep


def _jackknife_std(ba: _TrackBA, state, size: tuple[int, int], free_k: int, cfg: StartConfig) -> float:
    """Delete-a-block jackknife standard deviation of the log focal length: the corners are
    grouped by a ``jackknife_grid`` x ``jackknife_grid`` grid over the first view, and the
    refinement is repeated without each group. Unlike the Gauss-Newton variance it sees
    track errors that neighbouring corners share and a misfit of the model."""
    R, t, rho, K = state
    g = cfg.jackknife_grid
    if g < 2:
        return 0.0
    H, W = size
    p0 = ba.obs[0]
    cell = (np.clip(p0[:, 0] * g // W, 0, g - 1) * g + np.clip(p0[:, 1] * g // H, 0, g - 1)).astype(int)
    logs = []
    for c in np.unique(cell):
        rest = cell != c
        if rest.sum() < cfg.min_tracks:
            continue
        sub = _TrackBA(ba.obs[:, rest], cfg.loss_px)
        logs.append(math.log(sub.solve(R, t, rho[rest], K, free_k=free_k, iters=cfg.refine_iters)[4][0]))
    if len(logs) < 2:
        return math.inf
    x = np.asarray(logs)
    return float(np.sqrt((len(x) - 1) / len(x) * ((x - x.mean()) ** 2).sum()))


def _consistent(ba: _TrackBA, state, cfg: StartConfig) -> np.ndarray:
    """[n] bool: the corners whose largest reprojection error over the views is within
    ``trim_factor`` x the median of those errors (at least ``trim_min_px``)."""
    err = np.linalg.norm(ba._project(*state)[-1], axis=-1).max(0)
    return err <= max(cfg.trim_min_px, cfg.trim_factor * float(np.median(err)))


def estimate_start(views: CornerViews, size: tuple[int, int], fov_hint_deg: float | None = None,
                   principal_point: bool = False, config: StartConfig | None = None) -> FocalStart:
    """The focal length's start at the working size (H, W) from ``views``: a sweep (or the
    hint alone), then a refinement with the focal length free. Falls back to the hint, or
    the default field of view, with a warning, when the views do not constrain it."""
    cfg = config or StartConfig()
    H, W = size
    centre = np.array([(W - 1) / 2.0, (H - 1) / 2.0])

    def K_of(f):
        return np.array([f, f, *centre])

    fallback_fov = cfg.default_fov_deg if fov_hint_deg is None else fov_hint_deg
    fallback = FocalStart(K_of(focal_for_fov(fallback_fov, W)), math.inf, False,
                          "default" if fov_hint_deg is None else "hint")
    tracks = views.tracks()
    m, n = tracks.shape[:2]
    if m < 2 or n < cfg.min_tracks:
        log.warning("the first %d frames do not show enough camera motion to estimate the focal "
                    "length: using a %.0f-degree field of view", views.frames, fallback_fov)
        return fallback
    rigid = _epipolar_inliers(tracks, cfg.epipolar_px)
    if rigid.sum() >= cfg.min_tracks:
        tracks = tracks[:, rigid]
    if fov_hint_deg is None:
        lo, hi = (focal_for_fov(v, W) for v in reversed(cfg.fov_range_deg))
        candidates = np.exp(np.linspace(np.log(lo), np.log(hi), cfg.steps))
    else:
        candidates = np.array([focal_for_fov(fov_hint_deg, W)])
    free_k = 3 if principal_point else 1
    ba = _TrackBA(tracks, cfg.loss_px)
    cost, R, t, rho, K, info = _sweep_and_refine(ba, candidates, K_of, free_k, cfg)
    for _ in range(cfg.trim_rounds):
        keep = _consistent(ba, (R, t, rho, K), cfg)
        if keep.all() or keep.sum() < cfg.min_tracks:
            break
        ba = _TrackBA(ba.obs[:, keep], cfg.loss_px)
        cost, R, t, rho, K, info = _sweep_and_refine(ba, candidates, K_of, free_k, cfg)
    n = ba.n
    sigma2 = 2.0 * cost / max(2 * (m - 1) * n - 6 * (m - 1) - n - free_k, 1)
    try:
        # Information of the log focal length with the poses eliminated (the scale
        # gauge's direction is removed by the pseudo-inverse).
        cov = np.linalg.pinv(info, rcond=1e-10, hermitian=True) * sigma2
        std = float(np.sqrt(max(cov[-free_k, -free_k], 0.0)))
    except np.linalg.LinAlgError:
        std = math.inf
    std = max(std, _jackknife_std(ba, (R, t, rho, K), size, free_k, cfg))
    if not np.isfinite(std) or std > cfg.max_std or not np.all(np.isfinite(K)) or K[0] <= 0:
        log.warning("the camera motion of the first %d frames does not constrain the focal length "
                    "(relative std %.2g): starting from a %.0f-degree field of view; the global "
                    "BAs refine it where the later motion does", views.frames, std, fallback_fov)
        fallback.views, fallback.corners, fallback.focal_std = m, n, std
        return fallback
    if not principal_point:
        K[2:] = centre
    return FocalStart(K, std, True, "sweep" if fov_hint_deg is None else "hint", m, n)
