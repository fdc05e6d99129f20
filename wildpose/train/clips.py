"""Training clips: short posed RGB-D snippets with per-edge motion masks, sampled the way
the paper's supplement describes (7 frames whose neighbours are 8-96 px apart in mean
flow), augmented, and brought to the fixed training resolution.

Two sources give the same :class:`RawClip`:

- :class:`SynthClips`: sequences rendered on the fly by :mod:`wildpose.synth` (Kubric-style
  camera motions, static or with moving objects, 24 frames each as in the paper's Kubric
  set), with the exact per-edge masks (a pixel of frame i is dynamic for edge (i, j) when
  its 3-D point moved between the times of i and j);
- :class:`FolderClips`: posed RGB-D folders: the TUM layout (``rgb.txt``, ``depth.txt``,
  ``groundtruth.txt``, ``intrinsics.txt``; optional ``masks/``), e.g. the output of
  ``wp-synth``, or TUM RGB-D / Bonn sequences given an ``intrinsics.txt``; or the
  posed RGB-D layout (``rgb/``, ``depth/``, ``poses.txt``, ``K.txt``). A folder's masks
  are per frame, so an edge's mask is its source frame's; a folder without masks counts
  as static.

:func:`prepare_clip` turns a raw clip into a :class:`Clip` of tensors: images at the
training size (random centre zoom, colour jitter, greyscale, blur), ground-truth
world-to-camera poses, the ground-truth disparity and every edge's static fraction at 1/8
resolution, intrinsics at 1/8 resolution.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..errors import InputError, MissingInputError
from ..geometry.lie import se3_from_matrix, se3_inv
from ..io.frames import nearest_timestamps, read_tum_listing
from ..io.intrinsics import crop_intrinsics, parse_intrinsics, resize_intrinsics
from ..io.outputs import read_tum
from ..tracker.edges import frame_distance
from .config import ClipConfig

__all__ = ["RawClip", "Clip", "SynthClips", "FolderClips", "sample_frames",
           "prepare_clip", "make_clip", "ClipFeed"]


@dataclass
class RawClip:
    """A clip at source resolution.

    rgb [T, H, W, 3] uint8; depth [T, H, W] float32 metres (0 = missing); c2w [T, 4, 4];
    intrinsics [4] (fx, fy, cx, cy) in source pixels; dynamic [T, T, H, W] bool, True where
    the pixel of frame i is not static for edge (i, j), or None (a static clip);
    has_masks: whether ``dynamic`` is annotation (False: a folder without masks/, counted
    static but not used to supervise the mask head).
    """

    rgb: np.ndarray
    depth: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray
    dynamic: np.ndarray | None
    has_masks: bool


@dataclass
class Clip:
    """A clip ready for the unrolled operator + BA, all tensors.

    images [T, 3, H, W] in [0, 1]; poses [T, 7] ground-truth world-to-camera SE3; disps
    [T, h, w] ground-truth disparity at 1/8 resolution (0 where no depth); intrinsics [4] at
    1/8 resolution; static [T, T, h, w] in [0, 1], the static fraction of each 1/8 cell for
    edge (i, j); has_masks as in :class:`RawClip`.
    """

    images: Tensor
    poses: Tensor
    disps: Tensor
    intrinsics: Tensor
    static: Tensor
    has_masks: bool

    def to(self, device) -> "Clip":
        """The clip with its tensors on ``device``."""
        return Clip(*(getattr(self, k).to(device) for k in
                      ("images", "poses", "disps", "intrinsics", "static")), self.has_masks)


def disparity8(depth: np.ndarray) -> Tensor:
    """[T, H, W] depth -> [T, H/8, W/8] mean disparity of each cell's valid pixels (0 = none)."""
    d = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
    valid = (d > 0).float()
    inv = torch.where(d > 0, 1.0 / d.clamp(min=1e-6), torch.zeros_like(d))
    s = F.avg_pool2d(inv[:, None], 8)[:, 0]
    n = F.avg_pool2d(valid[:, None], 8)[:, 0]
    return torch.where(n > 0, s / n.clamp(min=1e-6), torch.zeros_like(s))


def _eighth(intrinsics) -> Tensor:
    """Intrinsics [4] float32 at 1/8 resolution, computed in float64 (pixel-centre rule)."""
    return torch.tensor(resize_intrinsics(intrinsics, 1 / 8).tolist())


def sample_frames(c2w: np.ndarray, disps8: Tensor, intrinsics, count: int,
                  flow_range: tuple[float, float], max_gap: int, rng: np.random.Generator,
                  tries: int = 20) -> list[int] | None:
    """A random walk of ``count`` frame indices, each step 1..max_gap frames long and
    ``flow_range`` apart in mean rigid flow, or None when no walk is found.

    The flow is the ground truth's (DROID-SLAM's frame distance with beta = 1, both
    directions) in source pixels; c2w [N, 4, 4], disps8 [N, H/8, W/8] the ground-truth
    disparity at 1/8 resolution (:func:`disparity8`), intrinsics in source pixels."""
    n = len(c2w)
    lo, hi = flow_range
    w2c = se3_inv(se3_from_matrix(torch.from_numpy(np.asarray(c2w, dtype=np.float64)))).float()
    k8 = _eighth(intrinsics)
    flows: dict[int, np.ndarray] = {}
    for _ in range(tries):
        walk = [int(rng.integers(0, max(1, n - count + 1)))]
        while len(walk) < count:
            i = walk[-1]
            js = torch.arange(i + 1, min(n, i + max_gap + 1))
            if not js.numel():
                break
            if i not in flows:
                ii = torch.full_like(js, i)
                flows[i] = 8.0 * frame_distance(w2c, disps8, k8, ii, js, beta=1.0, stride=2).numpy()
            ok = js[(flows[i] >= lo) & (flows[i] <= hi)]
            if not ok.numel():
                break
            walk.append(int(ok[int(rng.integers(ok.numel()))]))
        if len(walk) == count:
            return walk
    return None


class SynthClips:
    """Clips from sequences rendered on the fly (see the module docstring).

    Args:
        config: :class:`ClipConfig`.
        dynamic: (min, max) independently moving objects per sequence; (0, 0) for the
            static pre-training stage.
        sequence_frames: frames rendered per sequence (one clip is drawn from each).
        render_size: (height, width) of the rendering; default the training size.
    """

    def __init__(self, config: ClipConfig | None = None, dynamic: tuple[int, int] = (0, 0),
                 sequence_frames: int = 24, render_size: tuple[int, int] | None = None):
        self.cfg = config or ClipConfig()
        if dynamic[0] < 0 or dynamic[1] < dynamic[0]:
            raise InputError(f"SynthClips: dynamic must be (min, max) with 0 <= min <= max, got {dynamic}")
        if sequence_frames < self.cfg.frames:
            raise InputError(f"SynthClips: sequence_frames ({sequence_frames}) must be at least "
                             f"the clip's {self.cfg.frames} frames")
        self.dynamic = dynamic
        self.sequence_frames = sequence_frames
        self.render_size = render_size or self.cfg.size

    def __repr__(self) -> str:
        return f"SynthClips(dynamic={self.dynamic}, sequence_frames={self.sequence_frames})"

    def draw(self, rng: np.random.Generator) -> RawClip:
        from ..synth.config import SceneConfig
        from ..synth.motion import CAMERA_MOTIONS
        from ..synth.sequence import generate

        h, w = self.render_size
        lo, hi = self.cfg.flow_range
        for _ in range(20):
            n_dyn = int(rng.integers(self.dynamic[0], self.dynamic[1] + 1))
            # speed_px is per frame at 512 px width; clip steps are 1..max_gap frames, so a
            # per-frame speed of lo / 2 .. hi / 2 reaches the flow range in a few steps.
            scene = SceneConfig(
                height=h, width=w, frames=self.sequence_frames, seed=int(rng.integers(2 ** 31)),
                layout=str(rng.choice(["room", "room", "street"])),
                motion=str(rng.choice(CAMERA_MOTIONS)),
                speed_px=float(np.exp(rng.uniform(np.log(max(lo / 2, 0.5)), np.log(hi / 2)))),
                dynamic=n_dyn, coverage=float(rng.uniform(0.1, 0.4)) if n_dyn else 0.15,
                texture_size=int(2 ** np.clip(np.floor(np.log2(w / 2)), 5, 8)))
            seq = generate(scene)
            scale = 512 / w  # the flow range is in pixels at 512 px width
            walk = sample_frames(seq.c2w, disparity8(seq.depth), seq.intrinsics, self.cfg.frames,
                                 (lo / scale, hi / scale), self.cfg.max_gap, rng)
            if walk is None:
                continue
            dynamic = None
            if n_dyn:
                t = len(walk)
                dynamic = np.zeros((t, t) + seq.depth.shape[1:], dtype=bool)
                for a, i in enumerate(walk):
                    for b, j in enumerate(walk):
                        if a != b:
                            _, moved = seq.scene.motion_between(float(seq.timestamps[i]),
                                                                float(seq.timestamps[j]))
                            dynamic[a, b] = moved[seq.object_ids[i].astype(np.int64) + 1]
            return RawClip(seq.rgb[walk], seq.depth[walk], seq.c2w[walk], seq.intrinsics,
                           dynamic, has_masks=True)
        raise InputError("SynthClips: no clip within the flow range in 20 sequences; widen "
                         "ClipConfig.flow_range or max_gap")


def _tum_sequence(folder: Path, max_dt: float) -> dict:
    """A TUM-layout folder's frames with depth and a pose within ``max_dt`` seconds."""
    t_rgb, rgb = read_tum_listing(folder / "rgb.txt")
    t_d, dep = read_tum_listing(folder / "depth.txt")
    t_gt, c2w = read_tum(folder / "groundtruth.txt")
    calib = parse_intrinsics(file=folder / "intrinsics.txt")
    if calib.distortion is not None:
        raise InputError(f"{folder}/intrinsics.txt has distortion coefficients; training takes "
                         f"undistorted images (fx fy cx cy only)")
    d_order, g_order = np.argsort(t_d), np.argsort(t_gt)
    di = nearest_timestamps(t_d[d_order], t_rgb, max_dt)
    gi = nearest_timestamps(t_gt[g_order], t_rgb, max_dt)
    keep = np.nonzero((di >= 0) & (gi >= 0))[0]
    masks = folder / "masks"
    return {"rgb": [rgb[r] for r in keep], "depth": [dep[d_order[d]] for d in di[keep]],
            "c2w": c2w[g_order[gi[keep]]], "intrinsics": calib.intrinsics, "depth_scale": 5000.0,
            "masks": [masks / rgb[r].name for r in keep] if masks.is_dir() else None}


def _posed_rgbd_sequence(folder: Path) -> dict:
    """A folder in the posed RGB-D layout (depth in millimetres, no masks)."""
    from ..synth.compositing import posed_rgbd_listing

    rgb, depth, c2w, intrinsics = posed_rgbd_listing(folder)
    return {"rgb": rgb, "depth": depth, "c2w": c2w, "intrinsics": intrinsics,
            "depth_scale": 1000.0, "masks": None}


class FolderClips:
    """Clips from posed RGB-D folders: the TUM layout (see the module docstring; depth PNGs
    at 5000 per metre, frames the rgb.txt entries with a depth map and a pose within
    ``max_dt`` seconds), or the posed RGB-D layout (``rgb/``, ``depth/`` in millimetres,
    ``poses.txt`` camera-to-world, ``K.txt``). A folder is chosen uniformly per clip.
    """

    TUM_FILES = ("rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.txt")

    def __init__(self, folders: list[str | Path], config: ClipConfig | None = None,
                 max_dt: float = 0.02):
        self.cfg = config or ClipConfig()
        if not folders:
            raise InputError("FolderClips: no folders given")
        self.sequences = []
        for folder in map(Path, folders):
            if not folder.is_dir():
                raise MissingInputError(f"training folder not found: {folder}")
            if (folder / "rgb.txt").is_file():
                missing = [n for n in self.TUM_FILES if not (folder / n).is_file()]
                if missing:
                    raise MissingInputError(f"{folder} is not a TUM-layout training folder: it "
                                            f"lacks {', '.join(missing)}")
                seq = _tum_sequence(folder, max_dt)
            elif (folder / "poses.txt").is_file():
                seq = _posed_rgbd_sequence(folder)
            else:
                raise MissingInputError(f"{folder} is no training folder: expected rgb.txt, "
                                        f"depth.txt, groundtruth.txt, intrinsics.txt (TUM layout) "
                                        f"or rgb/, depth/, poses.txt, K.txt")
            if len(seq["rgb"]) < self.cfg.frames:
                raise InputError(f"{folder}: {len(seq['rgb'])} frames have depth and a pose, "
                                 f"fewer than a clip's {self.cfg.frames}")
            self.sequences.append({"folder": folder, **seq})

    def __repr__(self) -> str:
        return f"FolderClips({[str(s['folder']) for s in self.sequences]})"

    @staticmethod
    def _read(path: Path, flags) -> np.ndarray:
        img = cv2.imread(str(path), flags)
        if img is None:
            raise InputError(f"cannot read {path}")
        return img

    def _depth(self, path: Path, scale: float) -> np.ndarray:
        d = self._read(path, cv2.IMREAD_UNCHANGED).astype(np.float32) / scale
        if not np.isfinite(d).all():
            raise InputError(f"{path}: depth holds NaN or inf")
        return d

    def draw(self, rng: np.random.Generator) -> RawClip:
        for _ in range(20):
            s = self.sequences[int(rng.integers(len(self.sequences)))]
            if "disps8" not in s:  # the walk looks at every frame: their 1/8 disparity, once
                depth = [self._depth(p, s["depth_scale"]) for p in s["depth"]]
                s["width"] = depth[0].shape[1]
                s["disps8"] = torch.cat([disparity8(d[None]) for d in depth])
            scale = 512 / s["width"]
            lo, hi = self.cfg.flow_range
            walk = sample_frames(s["c2w"], s["disps8"], s["intrinsics"], self.cfg.frames,
                                 (lo / scale, hi / scale), self.cfg.max_gap, rng)
            if walk is None:
                continue
            rgb = np.stack([self._read(s["rgb"][k], cv2.IMREAD_COLOR)[..., ::-1] for k in walk])
            dynamic = None
            if s["masks"] is not None:
                per_frame = []
                for k in walk:
                    m = s["masks"][k]
                    per_frame.append(self._read(m, cv2.IMREAD_GRAYSCALE) > 127 if m.is_file()
                                     else np.zeros(rgb.shape[1:3], dtype=bool))
                per_frame = np.stack(per_frame)
                dynamic = np.repeat(per_frame[:, None], len(walk), axis=1)
            depth = np.stack([self._depth(s["depth"][k], s["depth_scale"]) for k in walk])
            return RawClip(np.ascontiguousarray(rgb), depth, s["c2w"][walk],
                           s["intrinsics"], dynamic, has_masks=s["masks"] is not None)
        raise InputError(f"{self!r}: no clip within the flow range in 20 tries; widen "
                         f"ClipConfig.flow_range or max_gap")


def _jitter(images: Tensor, rng: np.random.Generator) -> Tensor:
    """Colour jitter with one draw for the whole clip (photometric constancy holds within
    it), then greyscale / blur with probability 0.1 each. images [T, 3, H, W] in [0, 1]."""
    import kornia

    x = images
    x = kornia.enhance.adjust_brightness(x, float(rng.uniform(-0.25, 0.25)))
    x = kornia.enhance.adjust_contrast(x, float(rng.uniform(0.75, 1.25)))
    x = kornia.enhance.adjust_saturation(x, float(rng.uniform(0.75, 1.25)))
    x = kornia.enhance.adjust_hue(x, float(rng.uniform(-0.05, 0.05)) * 2 * np.pi)
    if rng.random() < 0.1:
        x = kornia.color.rgb_to_grayscale(x).expand_as(x)
    if rng.random() < 0.1:
        sigma = float(rng.uniform(0.1, 1.5))
        x = kornia.filters.gaussian_blur2d(x, (7, 7), (sigma, sigma))
    return x.clamp(0, 1)


def prepare_clip(raw: RawClip, config: ClipConfig, rng: np.random.Generator) -> Clip:
    """Zoom and crop to ``config.size`` (intrinsics follow), augment, and build the 1/8
    resolution ground truth. See :class:`Clip`."""
    H, W = config.size
    if H % 16 or W % 16:
        raise InputError(f"ClipConfig.size {config.size} must be multiples of 16")
    t, h0, w0 = raw.depth.shape
    zoom = 2 ** rng.uniform(0, config.max_zoom) if config.augment else 1.0
    s = max(H / h0, W / w0) * zoom
    hs, ws = max(H, int(round(h0 * s))), max(W, int(round(w0 * s)))
    sy, sx = hs / h0, ws / w0
    y0, x0 = (hs - H) // 2, (ws - W) // 2
    k = crop_intrinsics(resize_intrinsics(raw.intrinsics, sx, sy), top=y0, left=x0)

    def fit(a: np.ndarray, interp) -> np.ndarray:
        return cv2.resize(a, (ws, hs), interpolation=interp)[y0:y0 + H, x0:x0 + W]

    smooth = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    rgb = np.stack([fit(f, smooth) for f in raw.rgb])
    depth = np.stack([fit(d, cv2.INTER_NEAREST) for d in raw.depth])
    images = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255
    if config.augment:
        images = _jitter(images, rng)
    if raw.dynamic is not None:
        dyn = np.stack([np.stack([fit(raw.dynamic[a, b].astype(np.uint8), cv2.INTER_NEAREST)
                                  for b in range(t)]) for a in range(t)])
        static = 1.0 - F.avg_pool2d(torch.from_numpy(dyn).float().reshape(t * t, 1, H, W), 8)
        static = static.reshape(t, t, H // 8, W // 8)
    else:
        static = torch.ones(t, t, H // 8, W // 8)
    w2c = se3_inv(se3_from_matrix(torch.from_numpy(np.asarray(raw.c2w, dtype=np.float64)))).float()
    return Clip(images=images, poses=w2c, disps=disparity8(depth), intrinsics=_eighth(k),
                static=static, has_masks=raw.has_masks)



def make_clip(source, config: ClipConfig, seed: int, step: int, k: int) -> Clip:
    """Clip k of optimiser step ``step``: drawn and augmented with a generator seeded by
    (seed, step, k), so it is the same clip whichever process makes it, and when."""
    rng = np.random.default_rng([seed, step, k])
    return prepare_clip(source.draw(rng), config, rng)


def _worker_init() -> None:
    torch.set_num_threads(1)  # the workers share the cores: one thread each


class ClipFeed:
    """The clips of each optimiser step, made by ``workers`` processes up to ``ahead``
    steps in advance (rendering a 384x512 sequence takes seconds on a CPU core); with 0
    workers they are made in this process when asked for. Either way the same clips
    (:func:`make_clip`). Use as a context manager (it stops the workers)."""

    def __init__(self, source, config: ClipConfig, seed: int, batch: int, workers: int = 0,
                 ahead: int = 2):
        self.source, self.config, self.seed, self.batch = source, config, seed, batch
        self.ahead = max(1, ahead)
        self._pending: dict[int, list] = {}
        self._pool = None
        if workers > 0:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn, not fork: the parent may hold CUDA state and threads.
            self._pool = ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"),
                                             initializer=_worker_init)

    def clips(self, step: int) -> list[Clip]:
        if self._pool is None:
            return [make_clip(self.source, self.config, self.seed, step, k) for k in range(self.batch)]
        for s in range(step, step + self.ahead + 1):
            if s not in self._pending:
                self._pending[s] = [self._pool.submit(make_clip, self.source, self.config,
                                                      self.seed, s, k) for k in range(self.batch)]
        return [f.result() for f in self._pending.pop(step)]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "ClipFeed":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
