"""What the COLMAP export with tracks costs: fusion with and without tracks, and writing the
binary and the text model, on a generated scene's true depth (half resolution, as the depth
stage fuses it).

    python3 scripts/bench_export.py [--frames 40] [--size 240 320] [--points 300000] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from videodepth.colmap import colmap_model, write_colmap_binary, write_colmap_text
from videodepth.fusion import fuse_points
from wildpose.io.intrinsics import intrinsics_for_size
from wildpose.synth import SceneConfig, generate


def _timed(fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    ap.add_argument("--points", type=int, default=300_000, help="--colmap-points")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    seq = generate(SceneConfig(height=args.size[0], width=args.size[1], frames=args.frames, dynamic=2, seed=0))
    n, H, W = seq.depth.shape
    h, w = H // 2, W // 2
    depth = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in seq.depth])
    rgb = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in seq.rgb])
    static = np.stack([cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
                       for m in seq.dynamic_mask]) == 0
    K = intrinsics_for_size(seq.intrinsics, (H, W), (h, w))
    plain, t_plain = _timed(fuse_points, depth, rgb, seq.c2w, K, static=static)
    cloud, t_tracks = _timed(fuse_points, depth, rgb, seq.c2w, K, static=static, tracks=True)
    names = [f"{i:06d}.jpg" for i in range(n)]
    model, t_model = _timed(colmap_model, seq.c2w, seq.intrinsics, (H, W), names, cloud, depth_size=(h, w),
                            max_points=args.points)
    with tempfile.TemporaryDirectory() as tmp:
        _, t_bin = _timed(write_colmap_binary, tmp, None, None, None, None, model=model)
        _, t_txt = _timed(write_colmap_text, tmp, None, None, None, None, model=model)
        sizes = {p.name: p.stat().st_size for p in Path(tmp).iterdir()}
    res = {
        "frames": n, "depth_size": [h, w], "fused_points": len(cloud), "colmap_points": len(model.xyz),
        "observations": len(model.obs_point), "mean_track_length": len(model.obs_point) / max(len(model.xyz), 1),
        "fuse_s": t_plain, "fuse_with_tracks_s": t_tracks, "model_s": t_model, "write_bin_s": t_bin,
        "write_txt_s": t_txt, "bin_mb": sum(v for k, v in sizes.items() if k.endswith(".bin")) / 1e6,
        "txt_mb": sum(v for k, v in sizes.items() if k.endswith(".txt")) / 1e6,
        "mean_reprojection_px": float(np.mean(model.error)),
    }
    assert len(plain) == len(cloud)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>22}: {v:.3f}" if isinstance(v, float) else f"{k:>22}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
