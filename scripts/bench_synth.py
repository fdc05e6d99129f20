"""Speed of the synthetic scene generator.

Measures, at 384x512 with 6 objects (3 moving, 3 static) and a handheld camera:
- ``fps``: frames per second of ``generate`` (RGB + depth + ids + dynamic masks), scene
  construction (textures, calibration) included;
- ``render_fps``: the same without scene construction;
- ``flow_pairs_per_s``: ground-truth pairs (flow + occlusion + per-edge motion mask) per
  second, for pairs 1 to 8 frames apart.

Usage: ``python scripts/bench_synth.py [--json] [--threads 2] [--frames 60]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from wildpose.synth import SceneConfig, generate
from wildpose.synth.build import build_scene
from wildpose.synth.sequence import render_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--pairs", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = SceneConfig(height=384, width=512, frames=args.frames, dynamic=3, static_objects=3,
                      motion="handheld", seed=0)
    generate(SceneConfig(height=48, width=64, frames=2))  # warm-up (allocator, kernels)

    t0 = time.perf_counter()
    seq = generate(cfg)
    total = time.perf_counter() - t0

    scene, path = build_scene(cfg)
    t0 = time.perf_counter()
    render_frames(scene, path.c2w, seq.timestamps, cfg.photometric, cfg.fps, cfg.seed)
    render = time.perf_counter() - t0

    rng = np.random.default_rng(0)
    pairs = [(int(i), int(min(i + rng.integers(1, 9), len(seq) - 1)))
             for i in rng.integers(0, len(seq) - 1, args.pairs)]
    t0 = time.perf_counter()
    for i, j in pairs:
        seq.flow(i, j)
    flow_time = time.perf_counter() - t0

    result = {
        "fps": round(cfg.frames / total, 2),
        "render_fps": round(cfg.frames / render, 2),
        "flow_pairs_per_s": round(len(pairs) / flow_time, 2),
        "frames": cfg.frames, "height": cfg.height, "width": cfg.width,
        "objects": len(seq.scene.objects), "threads": args.threads,
        "dynamic_object_fraction": round(seq.info["dynamic_object_fraction"], 3),
        "mean_static_flow_px": round(seq.info["mean_static_flow_px"], 2),
        "torch": torch.__version__, "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>24}: {v}")


if __name__ == "__main__":
    main()
