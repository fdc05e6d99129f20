"""Flow accuracy of the weight-free update operator against the truth, on real video.

    python scripts/bench_flow.py [--frames 120:200] [--gaps 1 2 4] [--init-noise 0.7 5]
                                 [--set fb_sigma=2.0 ...] [--json]

hololens-000's HoloLens poses and sensor depth give every 1/8-res cell its true target
(:class:`~wildpose.frontend.oracle.GroundTruthFlowOperator`). For each pair (i, i + gap),
both ways, the operator starts from the truth plus a smooth random field of
``--init-noise`` cells RMS (the current geometry that the BA offers it) and its targets are
scored against the truth. Each start size is a separate report: 0.7 cells is a converging
BA's geometry, 5 cells a new keyframe's or a warm-up's, which the coarse levels of a flow
method have to recover (a locally normalised image was the best candidate ever measured at
0.7 and failed at 5; docs/decisions.md). Each report gives

- the median endpoint error and the share of cells more than 1 cell off, on sharp pairs and
  on blurred ones (either frame's variance of the Laplacian under 0.6 of the sequence's
  median), and the same for the start itself (what the operator adds to it);
- the calibration of its confidence: error by confidence bin, the share of the confidence
  that sits on cells more than 1 cell off, and the AUC with which the confidence ranks the
  cells within 1 cell above the others;
- the bias along the flow (:func:`flow_bias`): how much longer or shorter than the truth
  the flows come out, plain and confidence-weighted. It is the structured error that the BA
  turns into a wrong rotation or scale, where random error averages out.

The truth itself is about 1 % long. Warped through the HoloLens poses and sensor depth,
sharp pairs agree best with each other when fx and fy are 0.99 of ``K.txt``'s (mean
photometric error 8.43 against 8.69 grey levels over the video, and 0.99 wins in each third
of it). So a flow that matches the images shows a
bias of about -0.9 % at ``--truth-focal-scale 1`` and near 0 at 0.99. The tracker is not
held back by that 1 %: run with the scaled focal lengths, hololens-000 was no better.

It measures the flow alone, which is what limits the tracker on this sequence
(docs/decisions.md), in a minute instead of a full run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from wildpose.frontend.classical import DISConfig, DISFlowOperator
from wildpose.frontend.features import intrinsics_eighth
from wildpose.frontend.oracle import GroundTruthFlowOperator
from wildpose.geometry.projective import pixel_grid
from wildpose.io import FileDepthPrior, open_source, parse_intrinsics
from wildpose.pipeline import PoseConfig, working_preprocessor
from wildpose.tracker.keyframes import KeyframeStore

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CONF_BINS = (0.0, 0.05, 0.2, 0.4, 0.6, 0.8, 1.01)
BLUR_RATIO = 0.6


def smooth_field(h: int, w: int, rms: float, rng: np.random.Generator) -> torch.Tensor:
    """[h, w, 2] affine field (a shift plus a linear part over the image) of about ``rms``
    cells: the error of a flow induced by a slightly wrong pose is smooth like this."""
    shift = rng.normal(0.0, rms, 2)
    lin = rng.normal(0.0, rms / max(h, w), (2, 2))
    yy, xx = np.mgrid[0:h, 0:w]
    centred = np.stack([xx - w / 2, yy - h / 2], -1)
    return torch.from_numpy((shift + centred @ lin.T).astype(np.float32))


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a positive cell scores above a negative one (ties count half)."""
    from scipy.stats import rankdata
    ranks = rankdata(score)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def error_summary(err: np.ndarray) -> dict:
    return {"cells": int(err.size), "median_cells": float(np.median(err)),
            "share_over_1": float(np.mean(err > 1))}


def calibration(conf: np.ndarray, err: np.ndarray) -> dict:
    bins = []
    for lo, hi in zip(CONF_BINS[:-1], CONF_BINS[1:]):
        sel = (conf >= lo) & (conf < hi)
        if sel.any():
            bins.append({"confidence": [lo, min(hi, 1.0)], "share_of_cells": float(sel.mean()),
                         **error_summary(err[sel])})
    bad = err > 1
    return {"bins": bins, "auc": auc(conf, ~bad),
            "confidence_share_on_cells_over_1": float((conf * bad).sum() / max(conf.sum(), 1e-12))}


def flow_bias(target: np.ndarray, truth: np.ndarray, grid: np.ndarray, weight: np.ndarray) -> float:
    """Weighted mean error along the true flow, relative to the true flow's length:
    ``sum w (target - truth) . u / sum w |flow|`` with ``flow = truth - grid`` and ``u`` its
    direction (arrays [n, 2] of cells; ``weight`` [n]). Negative: flows come out short.

    Unlike the endpoint error this is the structured part the BA cannot average away: a
    constant -1 % shortens every rotation and translation it is fitted to (random error of
    0.3 cells costs under a millimetre)."""
    flow = truth - grid
    length = np.sqrt((flow ** 2).sum(-1))
    along = ((target - truth) * flow).sum(-1) / np.maximum(length, 1e-6)
    return float((weight * along).sum() / max(float((weight * length).sum()), 1e-12))


def run(frames: tuple[int, int], gaps: list[int], init_noise: float, dis: DISConfig,
        seed: int = 0, truth_focal_scale: float = 1.0) -> dict:
    root = SHARED / "hololens-000"
    if not root.is_dir():
        raise SystemExit(f"bench_flow: {root} not found (the shared data is needed)")
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    source = open_source(str(root / "rgb"), start=frames[0], end=frames[1])
    calib = parse_intrinsics(file=root / "K.txt")
    pre = working_preprocessor(PoseConfig(), calib, source)
    sensor = FileDepthPrior(root / "depth", pre, source=source)
    images = {f.index: torch.from_numpy(pre(f.rgb)).permute(2, 0, 1).float() / 255 for f in source}
    index = sorted(images)
    fx, fy, cx, cy = pre.intrinsics
    truth = GroundTruthFlowOperator.from_depth(
        {f: gt[f] for f in index}, {f: sensor.depth(f, torch.zeros(0)) for f in index},
        (fx * truth_focal_scale, fy * truth_focal_scale, cx, cy))
    operator = DISFlowOperator(dis)
    h, w = pre.working_size[0] // 8, pre.working_size[1] // 8
    store = KeyframeStore(h, w, intrinsics_eighth(torch.as_tensor(pre.intrinsics, dtype=torch.float32)))
    for f in index:
        store.append(f, 0.0, {**operator.encode(images[f]), "frame_index": torch.tensor(f)})
    sharpness = {f: cv2.Laplacian(np.ascontiguousarray(images[f].mean(0).numpy()), cv2.CV_32F).var()
                 for f in index}
    blurred = {f for f, s in sharpness.items() if s < BLUR_RATIO * np.median(list(sharpness.values()))}

    pos = {f: k for k, f in enumerate(index)}
    pairs = [(a, a + g) for g in gaps for a in index if a + g in pos]
    pairs += [(j, i) for i, j in pairs]
    rng = np.random.default_rng(seed)
    grid = pixel_grid(h, w)
    rows = {"sharp": [], "blurred": []}
    for chunk in range(0, len(pairs), 32):
        batch = pairs[chunk:chunk + 32]
        ii = torch.tensor([pos[i] for i, _ in batch])
        jj = torch.tensor([pos[j] for _, j in batch])
        fi, fj = store.edge_features(ii), store.edge_features(jj)
        ref, _ = truth.update(fi, fj, truth.init_edges(fi, fj), grid.expand(len(batch), h, w, 2), None)
        start = ref.target + torch.stack([smooth_field(h, w, init_noise, rng) for _ in batch])
        valid = ref.weight[..., 0] > 0
        upd, _ = operator.update(fi, fj, operator.init_edges(fi, fj), start, valid)
        err = (upd.target - ref.target).norm(dim=-1)
        err_start = (start - ref.target).norm(dim=-1)
        for e, (i, j) in enumerate(batch):
            m = valid[e]
            kind = "blurred" if i in blurred or j in blurred else "sharp"
            rows[kind].append((err[e][m].numpy(), err_start[e][m].numpy(), upd.weight[e, ..., 0][m].numpy(),
                               upd.target[e][m].numpy(), start[e][m].numpy(), ref.target[e][m].numpy(),
                               grid.expand(h, w, 2)[m].numpy()))

    out = {"frames": list(frames), "gaps": gaps, "init_noise_cells": init_noise,
           "truth_focal_scale": truth_focal_scale,
           "dis": dataclasses.asdict(dis), "blurred_frames": sorted(blurred)}
    for kind, r in rows.items():
        if not r:
            continue
        err, err_start, conf, target, begin, true, cells = (np.concatenate(x) for x in zip(*r))
        ones = np.ones_like(conf)
        out[kind] = {"pairs": len(r),
                     "operator": {**error_summary(err), "flow_bias": flow_bias(target, true, cells, ones)},
                     "start": {**error_summary(err_start), "flow_bias": flow_bias(begin, true, cells, ones)},
                     "confidence": {**calibration(conf, err),
                                    "flow_bias_weighted": flow_bias(target, true, cells, conf)}}
    return out


def _frames(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"frames are START:END, got {text!r}") from None
    if not 0 <= a < b - 1:
        raise argparse.ArgumentTypeError(f"frames {text!r} must satisfy 0 <= START < END - 1")
    return a, b


def _dis_config(settings: list[str]) -> DISConfig:
    fields = {f.name: f for f in dataclasses.fields(DISConfig)}
    values = {}
    for item in settings:
        name, _, value = item.partition("=")
        if name not in fields or not value:
            raise SystemExit(f"bench_flow: --set takes NAME=VALUE with NAME one of {sorted(fields)}, got {item!r}")
        kind = type(fields[name].default)
        if kind is bool:
            if value.lower() not in ("1", "0", "true", "false"):
                raise SystemExit(f"bench_flow: {name} takes 1/0/true/false, got {value!r}")
            values[name] = value.lower() in ("1", "true")
        else:
            values[name] = kind(value)
    return DISConfig(**values)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=_frames, default=(120, 200), help="START:END of hololens-000")
    ap.add_argument("--gaps", type=int, nargs="+", default=[1, 2, 4], help="frame gaps of the pairs")
    ap.add_argument("--init-noise", type=float, nargs="+", default=[0.7, 5.0],
                    help="RMS of the start's error (cells); one report per value")
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="DISConfig fields")
    ap.add_argument("--truth-focal-scale", type=float, default=1.0, metavar="S",
                    help="score against the truth computed with fx, fy scaled by S (the ground "
                         "truth explains the images best at about 0.99; see the module docstring)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if any(n < 0 for n in args.init_noise):
        raise SystemExit(f"bench_flow: --init-noise must be non-negative, got {args.init_noise}")
    if not 0.5 <= args.truth_focal_scale <= 2.0:
        raise SystemExit(f"bench_flow: --truth-focal-scale must be within 0.5-2, got {args.truth_focal_scale}")
    dis = _dis_config(args.set)
    reports = [run(args.frames, args.gaps, noise, dis, args.seed, args.truth_focal_scale)
               for noise in args.init_noise]
    if args.json:
        print(json.dumps(reports))  # one report per --init-noise value
        return 0
    for noise, res in zip(args.init_noise, reports):
        print(f"hololens-000 {args.frames[0]}:{args.frames[1]}, gaps {args.gaps}, start {noise} cells RMS off")
        for kind in ("sharp", "blurred"):
            if kind not in res:
                continue
            r = res[kind]
            op, st, cf = r["operator"], r["start"], r["confidence"]
            print(f"{kind}: {r['pairs']} pairs; error median {op['median_cells']:.3f} cells, "
                  f"{op['share_over_1']:.3f} over 1 (start: {st['median_cells']:.3f}, {st['share_over_1']:.3f}); "
                  f"bias along the flow {100 * op['flow_bias']:+.2f} % ({100 * cf['flow_bias_weighted']:+.2f} % "
                  f"confidence-weighted; start {100 * st['flow_bias']:+.2f} %); "
                  f"confidence AUC {cf['auc']:.3f}, its share on cells over 1: "
                  f"{cf['confidence_share_on_cells_over_1']:.3f}")
            for b in cf["bins"]:
                print(f"   confidence {b['confidence'][0]:.2f}-{b['confidence'][1]:.2f}: "
                      f"{b['share_of_cells']:.2f} of cells, "
                      f"median error {b['median_cells']:.2f}, {b['share_over_1']:.2f} over 1")
    return 0


if __name__ == "__main__":
    sys.exit(main())
