"""Tiny datasets written in their exact on-disk formats, for the eval tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation


def smooth_trajectory(n: int, seed: int = 0, length: float = 2.0) -> np.ndarray:
    """``[n, 4, 4]`` c2w poses along a curved path with rotating cameras."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n)
    pos = np.stack([length * s, 0.3 * np.sin(4 * s), 0.2 * np.cos(3 * s)], 1) + 0.001 * rng.standard_normal((n, 3))
    rot = Rotation.from_rotvec(np.stack([0.2 * s, 0.5 * np.sin(2 * s), 0.1 * s], 1)).as_matrix()
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = rot, pos
    return out


def write_image(path: Path, h: int = 24, w: int = 32, value: int = 100, gray: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w) if gray else (h, w, 3), value, np.uint8)
    if not gray:
        img[..., 0] = 10  # BGR blue channel, so RGB conversion is visible
    cv2.imwrite(str(path), img)


def tum_lines(t: np.ndarray, c2w: np.ndarray) -> str:
    q = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()
    return "".join(f"{ti:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {a:.9f} {b:.9f} {c:.9f} {d:.9f}\n"
                   for ti, p, (a, b, c, d) in zip(t, c2w[:, :3, 3], q))


def write_tum_sequence(folder: Path, n: int = 6, *, gt_c2w: np.ndarray | None = None, depth: np.ndarray | None = None,
                       h: int = 24, w: int = 32, t0: float = 1305031102.0, dt: float = 1 / 30,
                       gt_offset: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """A TUM-layout sequence: rgb.txt, depth.txt, groundtruth.txt, rgb/, depth/ (PNG 5000/m).

    Ground truth is stamped ``gt_offset`` s after each frame (inside TUM's 0.02 s gap).
    ``depth`` ``[n, h, w]`` metres (default: constant 2 m). Returns (frame times, gt c2w).
    """
    folder.mkdir(parents=True, exist_ok=True)
    t = t0 + dt * np.arange(n)
    gt_c2w = smooth_trajectory(n) if gt_c2w is None else gt_c2w
    depth = np.full((n, h, w), 2.0) if depth is None else depth
    rgb_lines, d_lines = ["# color images\n# file: 'x.bag'\n# timestamp filename\n"], ["# depth\n"]
    for i, ti in enumerate(t):
        write_image(folder / "rgb" / f"{ti:.6f}.png", h, w, 50 + i)
        (folder / "depth").mkdir(exist_ok=True)
        cv2.imwrite(str(folder / "depth" / f"{ti + 0.001:.6f}.png"), np.round(depth[i] * 5000).astype(np.uint16))
        rgb_lines.append(f"{ti:.6f} rgb/{ti:.6f}.png\n")
        d_lines.append(f"{ti + 0.001:.6f} depth/{ti + 0.001:.6f}.png\n")
    (folder / "rgb.txt").write_text("".join(rgb_lines))
    (folder / "depth.txt").write_text("".join(d_lines))
    (folder / "groundtruth.txt").write_text("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
                                            + tum_lines(t + gt_offset, gt_c2w))
    return t, gt_c2w
