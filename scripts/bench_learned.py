"""Speed and memory of the learned frontend at full size (random weights unless checkpoints
are given): MASt3R encoder + adapters per frame, pair decoder + mask head per edge, and
one update iteration (correlation lookup + ConvGRU + heads) per edge.

    python scripts/bench_learned.py --json                # 384x512, CUDA if present
    python scripts/bench_learned.py --json --device cpu --frames 2 --edges 2 --iters 2

Prints one JSON object: encoder_ms_per_frame, decoder_ms_per_edge, update_ms_per_edge,
corr_init_ms_per_edge, peak_mem_mb (CUDA: peak allocated by torch; CPU: peak resident set
of the process, weights included), device, and the settings used.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time

import torch

from wildpose.frontend.learned import LearnedFrontendConfig, build_learned_frontend, learned_frontend
from wildpose.geometry import pixel_grid
from wildpose.nets import MASt3RBackbone, WildPoseConfig, WildPoseNet
from wildpose.runtime import resolve_device, synchronize


def _parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print only the JSON result")
    p.add_argument("--device", default="auto", help="auto (CUDA if present), cpu or cuda[:k]")
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--frames", type=int, default=3, help="frames encoded (timed)")
    p.add_argument("--edges", type=int, default=4, help="edges decoded and updated per batch")
    p.add_argument("--iters", type=int, default=3, help="update iterations timed")
    p.add_argument("--corr", default="volume", choices=["volume", "features"])
    p.add_argument("--precision", default="release", choices=["release", "bfloat16", "float32"],
                   help="number formats on CUDA (LearnedFrontendConfig.precision)")
    p.add_argument("--weights", help="wildpose_v0.pth (default: random weights)")
    p.add_argument("--backbone", help="MASt3R checkpoint (default: the one in --weights)")
    p.add_argument("--tiny", action="store_true", help="tiny configuration (smoke test)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    return p.parse_args(argv)



def _timed(device, fn):
    synchronize(device)
    t = time.perf_counter()
    out = fn()
    synchronize(device)
    return out, (time.perf_counter() - t) * 1000.0


def main(argv=None) -> dict:
    args = _parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    cfg = LearnedFrontendConfig(precision=args.precision, corr=args.corr)
    torch.manual_seed(0)
    if args.weights:
        op, mk = build_learned_frontend(args.weights, args.backbone, device, cfg)
    else:
        net_cfg = WildPoseConfig.tiny() if args.tiny else WildPoseConfig()
        op, mk = learned_frontend(MASt3RBackbone(net_cfg.backbone), WildPoseNet(net_cfg),
                                  device, cfg)
    op.net.eval()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    g = torch.Generator().manual_seed(0)
    images = [torch.rand(3, args.height, args.width, generator=g).to(device)
              for _ in range(args.frames + 1)]
    h, w = args.height // 8, args.width // 8
    with torch.no_grad():
        # Warm-up on one extra frame and edge (kernel selection, allocator), not timed.
        warm = dict(op.encode(images[-1]), **mk.encode(images[-1]), image=images[-1])
        one = {k: v[None] for k, v in warm.items()}
        mk.init_edges(one, one)
        op.update(one, one, op.init_edges(one, one), pixel_grid(h, w, device=device)[None], None)

        per_frame, enc_ms = [], 0.0
        for im in images[:-1]:
            f, ms = _timed(device, lambda im=im: dict(op.encode(im), **mk.encode(im), image=im))
            per_frame.append(f)
            enc_ms += ms
        n = len(per_frame)
        ii = torch.arange(args.edges) % n
        jj = (ii + 1 + torch.arange(args.edges) // n) % n
        fi = {k: torch.stack([per_frame[i][k] for i in ii.tolist()]) for k in per_frame[0]}
        fj = {k: torch.stack([per_frame[j][k] for j in jj.tolist()]) for k in per_frame[0]}
        fi["index"] = ii.to(device)
        _, dec_ms = _timed(device, lambda: mk.init_edges(fi, fj))
        state, corr_ms = _timed(device, lambda: op.init_edges(fi, fj))
        coords = pixel_grid(h, w, device=device)[None].repeat(args.edges, 1, 1, 1) + 1.5
        upd_ms = 0.0
        for _ in range(args.iters):
            (_, state), ms = _timed(device, lambda: op.update(fi, fj, state, coords, None))
            upd_ms += ms

    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**20
        name = torch.cuda.get_device_name(device)
    else:
        rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak = rss_kb / 1024 if sys.platform != "darwin" else rss_kb / 2**20
        cpu = platform.processor() or platform.machine()
        name = f"cpu ({cpu}, {torch.get_num_threads()} threads)"
    result = {
        "encoder_ms_per_frame": round(enc_ms / n, 1),
        "decoder_ms_per_edge": round(dec_ms / args.edges, 1),
        "update_ms_per_edge": round(upd_ms / (args.iters * args.edges), 1),
        "corr_init_ms_per_edge": round(corr_ms / args.edges, 1),
        "peak_mem_mb": round(peak, 1),
        "device": name,
        "precision": args.precision if device.type == "cuda" else "float32",
        "height": args.height, "width": args.width, "frames": n, "edges": args.edges,
        "iters": args.iters, "corr": args.corr,
        "weights": "checkpoints" if args.weights else
                   ("random (tiny)" if args.tiny else "random (full size)"),
        "torch": torch.__version__,
    }
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
