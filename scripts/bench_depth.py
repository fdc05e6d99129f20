"""Benchmark of the consistent-video-depth stage (videodepth.cvd) and its fusion.

    python scripts/bench_depth.py --json

Sequences:
- ``hololens-000`` (../shared/data), every 10th frame (38 frames, the paper's Bonn-style
  "stride 10"), 540x360 input, CVD at 270x180; static scene.
- generator sequences (wildpose.synth) with moving objects.

Initialisation (``"init"`` in the JSON), chosen by ``--init``:
- ``simulated`` (default): the poses are the ground truth and the initial disparity is
  simulated BA output (ground-truth depth area-downsampled to 1/8, smooth 15 % log-depth
  noise, 10 % per-frame scale error; see ``videodepth.metrics.simulate_ba_init``); the static
  probability is the ground-truth motion mask at 1/8 for generator scenes, all-static for
  hololens.
- ``wp-pose``: the user's path, ``run_pose`` then ``run_depth`` (what ``wp-depth`` runs):
  the pose stage on the same frames gives the poses, the BA disparity (propagated to every
  frame) and the static probability; depth and its starting point are read back from
  ``depth.npz`` and mapped onto the input pixels through the pose stage's working crop; the
  ground truth is scaled into the reconstruction by the Sim(3) trajectory alignment. With
  ``--track-all-frames`` the pose stage tracks all 373 hololens frames and the depth stage
  gets every 10th (``wp-depth --depth-every 10``): the same 38 frames for depth, with poses
  from small baselines. The generator sequences are tracked whole either way. With
  ``--prior simulated`` both stages also get a depth prior (``--depth-prior``): a mono-depth
  network's output, simulated from the ground truth (``videodepth.metrics.
  simulate_mono_depth``), so the optimiser starts from the prior as MegaSaM's does.
  ``--inputs-cache DIR`` keeps the pose
  folders (and prior maps) in DIR and reuses them, so that experiments on the depth stage
  skip the pose stage (minutes); a kept folder is the output of the pose stage *at the time
  it was written*, so delete it after changing the pose stage. Reported numbers come from
  runs without the cache.

Metrics: Abs.Rel, delta < 1.25, log-RMSE against ground truth with one median-based
scale-and-shift per sequence (eval.metrics, MegaSaM protocol), at the ground truth's
resolution (predictions upsampled bilinearly), of the optimised depth (``_cvd``) and of the
optimiser's starting depth (``_init``: the initialisation as resampled onto its grid);
with ``--init wp-pose`` also ``_frame_scale``: each frame first scaled by its median ratio
to the ground truth (an oracle that takes out the tracker's scale drift along the video);
temporal consistency with the poses the
optimiser used (ground truth, or wp-pose's with ``--init wp-pose``) on static ground-truth
pixels; mesh Chamfer distance (cm) between the TSDF mesh of the
optimised depth and the TSDF mesh of ground-truth depth, both with the same poses and masks.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eval.datasets import load  # noqa: E402
from eval.metrics import DepthEvalConfig, depth_metrics  # noqa: E402
from videodepth.cvd import CVDConfig, optimize_depth  # noqa: E402
from videodepth.fusion import chamfer_distance, sample_mesh, tsdf_mesh  # noqa: E402
from videodepth.metrics import (  # noqa: E402
    local_trajectory_scale,
    simulate_ba_init,
    simulate_mono_depth,
    temporal_consistency,
)
from videodepth.pipeline import DEPTH_OUTPUTS as DEPTH_FILES  # noqa: E402
from wildpose.io.intrinsics import intrinsics_for_size  # noqa: E402

PRIOR = ("GT depth at 1/2 res, 15% smooth log-depth warp (correlated over 1/10 of the width), "
         "10% per-frame scale error")
INIT = ("GT poses; simulated BA disparity (GT depth at 1/8 res, 15% smooth log noise, "
        "10% per-frame scale error); static prob = GT motion mask at 1/8 (generator) / 1 (hololens)")


def _up(maps: np.ndarray, size) -> np.ndarray:
    return np.stack([cv2.resize(m, size[::-1], interpolation=cv2.INTER_LINEAR) for m in maps])


def _down_mask(mask: np.ndarray, factor: int) -> np.ndarray:
    h, w = mask.shape[1] // factor, mask.shape[2] // factor
    return np.stack([cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) for m in mask])


def frame_scaled(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``pred [N, H, W]`` with each frame scaled by its median ratio to ``gt`` (valid: gt > 0):
    the oracle that takes out the poses' scale drift along the video."""
    out = pred.astype(np.float64, copy=True)
    for k in range(len(pred)):
        ok = (gt[k] > 0) & (pred[k] > 0) & np.isfinite(pred[k])
        if ok.sum() > 10:
            out[k] *= np.median(gt[k][ok] / pred[k][ok])
    return out


def load_sequence(name: str, args) -> dict:
    """Frames given depth (``rgb``), their ground truth (``gt``, ``dynamic``, ``c2w``), the
    intrinsics ``K``, and what the pose stage tracks: ``tracked`` () -> all its frames,
    ``tracked_depth`` () -> their ground-truth depth (for a simulated prior), and
    ``positions`` of the depth frames among them."""
    if name == "hololens-000":
        full = load("deepvideomvs", args.data, "hololens-000")
        sel = np.arange(0, len(full), 10)
        seq = full.subset(sel)
        gt = np.stack([seq.depth(i) for i in range(len(seq))])
        out = {"rgb": np.stack(list(seq.frames())), "gt": gt, "dynamic": np.zeros(gt.shape, bool),
               "c2w": seq.gt_c2w, "K": seq.intrinsics}
        if args.track_all_frames:
            return {**out, "tracked": lambda: np.stack(list(full.frames())), "positions": sel,
                    "tracked_depth": lambda: np.stack([full.depth(i) for i in range(len(full))]),
                    "tracked_c2w": lambda: full.gt_c2w}
    else:
        from wildpose.synth import SceneConfig, generate

        seed = int(name.split("-")[-1])
        seq = generate(SceneConfig(height=240, width=320, frames=args.synth_frames, seed=seed,
                                   dynamic=2))
        out = {"rgb": seq.rgb, "gt": seq.depth, "dynamic": seq.dynamic_mask, "c2w": seq.c2w,
               "K": seq.intrinsics}
    n = len(out["rgb"])
    return {**out, "tracked": lambda: out["rgb"], "positions": np.arange(n),
            "tracked_depth": lambda: out["gt"], "tracked_c2w": lambda: out["c2w"]}


def run_simulated(seq: dict, args, cfg: CVDConfig) -> dict:
    """The optimiser alone, on ground-truth poses and a simulated BA disparity."""
    init = simulate_ba_init(seq["gt"], factor=8, noise=0.15, scale_jitter=0.1, seed=args.seed)
    static_prob = 1.0 - _down_mask(seq["dynamic"], 8)
    res = optimize_depth(seq["rgb"], seq["c2w"], seq["K"], init, static_prob, cfg)
    size = seq["gt"].shape[1:]
    return {"pred": _up(res.depth, size), "init": _up(res.init_depth, size), "c2w": seq["c2w"],
            "gt": seq["gt"], "metres_per_unit": 1.0, "half": res.depth,
            "cvd_s": res.stats["total_s"], "flow_s": res.stats["flow_s"],
            "pair_elements": res.stats.get("stage2_elements")}


def write_simulated_prior(depth: np.ndarray, folder: Path, seed: int) -> None:
    """``videodepth.metrics.simulate_mono_depth`` of ``depth`` as ``{frame:06d}.npy``
    (metres) in ``folder``, for ``--depth-prior``."""
    folder.mkdir(parents=True)
    for i, d in enumerate(simulate_mono_depth(depth, seed)):
        np.save(folder / f"{i:06d}.npy", d)


def run_pipeline(name: str, seq: dict, args, cfg: CVDConfig, work: Path) -> dict:
    """The user's path: ``run_pose`` then ``run_depth`` (what ``wp-depth`` runs, with
    ``--depth-every`` when the depth frames are a subset, and ``--depth-prior`` with
    ``--prior simulated``); depth and its initialisation read back from ``depth.npz`` and
    mapped onto the input pixels; the ground truth scaled into the reconstruction by the
    Sim(3) that aligns the trajectories at the depth frames."""
    from eval.metrics.trajectory import ate
    from videodepth.pipeline import DepthStageConfig, run_depth
    from wildpose.io.outputs import pose_preprocessor, read_pose_outputs
    from wildpose.pipeline import run_pose

    positions = seq["positions"]
    tracked = seq["tracked"]()
    every = int(positions[1] - positions[0])
    if not np.array_equal(positions, np.arange(0, len(tracked), every)):
        raise ValueError("the depth frames must be every k-th tracked frame")
    tag = f"{name}-{len(positions)}f" if len(positions) == len(tracked) else \
        f"{name}-{len(positions)}of{len(tracked)}f"
    folder = work / (tag + ("-prior" if args.prior == "simulated" else ""))
    prior = None
    if args.prior == "simulated":
        prior = folder.with_name(folder.name + "-maps")
        if not prior.is_dir():
            write_simulated_prior(seq["tracked_depth"](), prior, args.seed)
    if not (folder / "poses.npz").is_file():
        run_pose(tracked, seq["K"], folder, depth_prior=prior, overwrite=True, progress=False)
    if args.gt_poses:
        folder = gt_pose_folder(folder, seq["tracked_c2w"](), work / (folder.name + "-gtposes"))
    depth_cfg = DepthStageConfig(cvd=cfg, every=every, save_init=True, mesh=False, exports=(),
                                 preview=False, init=args.depth_init)
    summary = run_depth(folder, tracked, depth_prior=prior, config=depth_cfg, overwrite=True,
                        progress=False)
    pose = read_pose_outputs(folder)
    pre = pose_preprocessor(pose)
    with np.load(folder / "depth.npz") as f:
        depth, init = f["depth"], f["init_depth"]
    c2w = pose.c2w[positions]
    traj = ate(c2w, seq["c2w"])
    s = traj.scale  # ground-truth metres per reconstruction unit (pred -> GT Sim(3))
    size = seq["gt"].shape[1:]
    pred = np.stack([pre.to_input_resolution(d) for d in depth])
    half = np.stack([cv2.resize(d, (size[1] // 2, size[0] // 2), interpolation=cv2.INTER_AREA)
                     for d in pred])
    out = {"pred": pred, "init": np.stack([pre.to_input_resolution(d) for d in init]),
           "c2w": c2w, "gt": seq["gt"] / s, "metres_per_unit": s, "half": half,
           "cvd_s": summary["timings_s"]["cvd"], "flow_s": summary["cvd"]["flow_s"],
           "pair_elements": summary["cvd"].get("stage2_elements"), "aligned_c2w": traj.aligned_c2w,
           "prior_scale_to_poses": summary["prior_scale_to_poses"], "pose_ate_m": traj.rmse,
           "moving_pose": np.stack([pre.to_input_resolution(p) for p in pose.static_prob[positions]]) < 0.5}
    if (folder / "mvs.npz").is_file():
        with np.load(folder / "mvs.npz") as f:
            out["stereo_raw"] = np.stack([pre.to_input_resolution(1 / d) for d in f["raw_disparity"]])
            out["stereo_conf"] = np.stack([pre.to_input_resolution(c) for c in f["confidence"]])
        out["mvs"] = summary["mvs"]
    # The masks wp-depth writes for the depth frames (refined ones with the stereo start).
    masks = dict(pose.dynamic_masks())
    out["moving_depth"] = np.stack([masks[int(f)] for f in pose.frame_indices[positions]])
    return out


def gt_pose_folder(folder: Path, gt_c2w: np.ndarray, dest: Path) -> Path:
    """A copy of the pose folder ``folder`` whose poses are the ground truth brought into the
    reconstruction's frame and scale (Sim(3) of the ground truth onto the tracked poses), so
    that the depth stage runs on exact poses with the pose stage's other outputs; the
    keyframe disparities are divided by the local ratio of the two trajectories' scales
    (``videodepth.metrics.local_trajectory_scale``), which the tracker's drift varies."""
    import shutil

    from eval.metrics.trajectory import align_trajectory

    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(folder, dest, ignore=shutil.ignore_patterns(*DEPTH_FILES))
    with np.load(folder / "poses.npz") as f:
        arrays = {k: f[k] for k in f.files}
    aligned = align_trajectory(gt_c2w, arrays["c2w"], "sim3")[0]
    # The BA disparity follows the tracker's drifting scale: bring it into the exact poses'.
    local = local_trajectory_scale(arrays["c2w"], aligned)
    with np.load(folder / "keyframes.npz") as f:
        kf = {k: f[k] for k in f.files}
    kf["disps"] = (kf["disps"] / local[arrays["keyframe_indices"]][:, None, None]).astype(np.float32)
    np.savez(dest / "keyframes.npz", **kf)
    arrays["c2w"] = aligned
    np.savez(dest / "poses.npz", **arrays)
    return dest


def evaluate(name: str, args, cfg: CVDConfig, mesh: bool, work: Path) -> dict:
    seq = load_sequence(name, args)
    r = run_simulated(seq, args, cfg) if args.init == "simulated" else \
        run_pipeline(name, seq, args, cfg, work)
    gt, K = r["gt"], np.asarray(seq["K"], np.float64)
    proto = DepthEvalConfig(alignment="median_scale_shift")
    m_cvd, m_init = depth_metrics(r["pred"], gt, proto), depth_metrics(r["init"], gt, proto)
    static_gt = (gt > 0) & ~seq["dynamic"]
    out = {
        "frames": int(len(gt)), "cvd_size": list(r["half"].shape[1:]),
        "absrel_init": m_init.abs_rel, "absrel_cvd": m_cvd.abs_rel,
        "delta125_init": m_init.delta1, "delta125_cvd": m_cvd.delta1,
        "logrmse_init": m_init.log_rmse, "logrmse_cvd": m_cvd.log_rmse,
        "temporal_consistency_init": temporal_consistency(r["init"], r["c2w"], K, static_gt),
        "temporal_consistency_cvd": temporal_consistency(r["pred"], r["c2w"], K, static_gt),
        "cvd_s": r["cvd_s"], "cvd_s_per_frame": r["cvd_s"] / len(gt),
        "flow_s": r["flow_s"], "pair_elements": r["pair_elements"],
    }
    for key in ("pose_ate_m", "prior_scale_to_poses"):  # wp-pose only
        if key in r:
            out[key] = r[key]
    if args.init == "wp-pose":  # the oracle without the tracker's scale drift: one scale per frame
        for kind, depth in (("init", r["init"]), ("cvd", r["pred"])):
            m = depth_metrics(frame_scaled(depth, gt), gt, proto)
            out[f"absrel_{kind}_frame_scale"], out[f"delta125_{kind}_frame_scale"] = m.abs_rel, m.delta1
    if "moving_depth" in r:  # wp-pose only: the masks, before and after the depth stage
        out.update(mask_metrics(r["moving_pose"], r["moving_depth"], seq["dynamic"], gt > 0))
        m_static = depth_metrics(np.where(seq["dynamic"], 0, r["pred"]), np.where(seq["dynamic"], 0, gt), proto)
        out["delta125_static_cvd"] = m_static.delta1
    if "stereo_raw" in r:  # the stereo alone (raw), on its confident pixels
        conf = r["stereo_conf"] > 0.5
        valid = (gt > 0.1) & ~seq["dynamic"]
        m_conf = depth_metrics(np.where(conf, r["stereo_raw"], 0), gt, proto)
        out.update({"stereo_confident_coverage": float((conf & valid).sum() / max(valid.sum(), 1)),
                    "absrel_stereo_confident": m_conf.abs_rel, "delta125_stereo_confident": m_conf.delta1,
                    "mvs_s_per_frame": r["mvs"]["mvs_s_per_frame"], "mvs_peak_rss_mb": r["mvs"]["peak_rss_mb"],
                    "mvs_sources_per_frame": r["mvs"]["sources_per_frame"]})
    if mesh and "aligned_c2w" in r:  # against the sensor's mesh, both in the GT frame (cm)
        out["mesh_chamfer_gt_cm"] = mesh_chamfer_to_sensor(seq, r)
    if mesh:  # on the (H // 2, W // 2) grid of the input frames; in ground-truth centimetres
        depth = r["half"]
        hd, wd = depth.shape[1:]
        small = np.stack([cv2.resize(f, (wd, hd), interpolation=cv2.INTER_AREA) for f in seq["rgb"]])
        gt_small = np.stack([cv2.resize(g, (wd, hd), interpolation=cv2.INTER_NEAREST) for g in gt])
        static = _down_mask(seq["dynamic"], 2)[:, :hd, :wd] < 0.5
        K_half = intrinsics_for_size(K, gt.shape[1:], (hd, wd))
        mesh_cvd = tsdf_mesh(depth, small, r["c2w"], K_half, static)
        mesh_gt = tsdf_mesh(gt_small, small, r["c2w"], K_half, static)
        out["mesh_chamfer_cm"] = 100 * r["metres_per_unit"] * chamfer_distance(
            sample_mesh(mesh_cvd, 30000), sample_mesh(mesh_gt, 30000))
    return out


def mask_metrics(moving_pose: np.ndarray, moving_depth: np.ndarray, dynamic: np.ndarray,
                 valid: np.ndarray) -> dict:
    """Pixels marked moving (all, and static ground truth) and IoU with the true dynamic
    mask, of the pose stage's masks and of those the depth stage writes."""
    out = {}
    for tag, m in (("pose", moving_pose), ("depth", moving_depth)):
        m = m.astype(bool)
        out[f"moving_fraction_{tag}"] = float(m[valid].mean())
        out[f"false_moving_fraction_{tag}"] = float(m[valid & ~dynamic].mean())
        if dynamic.any():
            out[f"mask_iou_{tag}"] = float((m & dynamic).sum() / max((m | dynamic).sum(), 1))
    return out


def mesh_chamfer_to_sensor(seq: dict, r: dict) -> float:
    """Chamfer distance (cm) of the TSDF mesh of the predicted depth (metric by the Sim(3)
    trajectory alignment, at the aligned poses) to the TSDF mesh of the ground-truth depth
    at the ground-truth poses, on the (H // 2, W // 2) grid of the input frames."""
    depth = r["half"] * r["metres_per_unit"]
    hd, wd = depth.shape[1:]
    gt = seq["gt"]
    small = np.stack([cv2.resize(f, (wd, hd), interpolation=cv2.INTER_AREA) for f in seq["rgb"]])
    gt_small = np.stack([cv2.resize(g, (wd, hd), interpolation=cv2.INTER_NEAREST) for g in gt])
    K_half = intrinsics_for_size(np.asarray(seq["K"], np.float64), gt.shape[1:], (hd, wd))
    static = _down_mask(seq["dynamic"], 2)[:, :hd, :wd] < 0.5
    mesh_pred = tsdf_mesh(depth, small, r["aligned_c2w"], K_half, static)
    mesh_gt = tsdf_mesh(gt_small, small, seq["c2w"], K_half, static)
    return 100 * chamfer_distance(sample_mesh(mesh_pred, 30000), sample_mesh(mesh_gt, 30000))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--synth", type=int, nargs="*", default=[0, 1], help="generator seeds")
    ap.add_argument("--synth-frames", type=int, default=30)
    ap.add_argument("--stage1-iters", type=int, default=CVDConfig.stage1_iters)
    ap.add_argument("--stage2-iters", type=int, default=CVDConfig.stage2_iters)
    ap.add_argument("--si-scale", type=float, default=CVDConfig.si_scale,
                    help="scale anchor of the scale-invariant prior (0 = MegaSaM's fully invariant)")
    ap.add_argument("--grad-beta", type=float, default=CVDConfig.grad_beta,
                    help="sharpness of the gradient-matching weight (large = unweighted L1)")
    ap.add_argument("--w-normal", type=float, default=CVDConfig.w_normal,
                    help="weight of the normal term (MegaSaM: 5)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default=None, help="optimiser device, e.g. cuda (default: CPU)")
    ap.add_argument("--no-mesh", action="store_true",
                    help="skip the mesh Chamfer distance (it needs Open3D)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", choices=["simulated", "wp-pose"], default="simulated",
                    help="initial poses/disparity: GT poses + degraded GT depth, or the real pose stage")
    ap.add_argument("--track-all-frames", action="store_true",
                    help="with --init wp-pose: the pose stage tracks all 373 hololens frames and "
                         "the depth stage takes every 10th (wp-depth --depth-every 10)")
    ap.add_argument("--prior", choices=["none", "simulated"], default="none",
                    help="with --init wp-pose: a simulated mono-depth prior for both stages "
                         "(wp-depth --depth-prior)")
    ap.add_argument("--depth-init", choices=["mvs", "ba"], default="mvs",
                    help="with --init wp-pose: the depth stage's start (wp-depth --init)")
    ap.add_argument("--gt-poses", action="store_true",
                    help="with --init wp-pose: the depth stage runs on the ground-truth poses "
                         "(Sim(3)-aligned into the reconstruction), isolating it from the tracker")
    ap.add_argument("--inputs-cache", metavar="DIR",
                    help="with --init wp-pose: keep the pose-stage folders (and prior maps) in "
                         "DIR and reuse them on later runs")
    args = ap.parse_args()
    if args.init != "wp-pose" and (args.prior != "none" or args.track_all_frames or args.inputs_cache
                                   or args.gt_poses):
        ap.error("--prior, --track-all-frames, --gt-poses and --inputs-cache need --init wp-pose")
    torch.set_num_threads(args.threads)
    cfg = CVDConfig(stage1_iters=args.stage1_iters, stage2_iters=args.stage2_iters,
                    si_scale=args.si_scale, grad_beta=args.grad_beta, w_normal=args.w_normal,
                    device=args.device)
    init = INIT if args.init == "simulated" else f"wp-pose (weight-free frontend), start {args.depth_init}" + (
        ", ground-truth poses" if args.gt_poses else "") + (
        ", hololens: all frames tracked, depth on every 10th" if args.track_all_frames else "") + (
        f", depth prior: {PRIOR}" if args.prior == "simulated" else "")
    result = {"init": init, "threads": args.threads, "device": args.device or "cpu",
              "config": {"stage1_iters": cfg.stage1_iters, "stage2_iters": cfg.stage2_iters,
                         "si_scale": cfg.si_scale, "grad_beta": cfg.grad_beta,
                         "w_normal": cfg.w_normal,
                         "steps": list(cfg.flow.steps)},
              "sequences": {}}
    names = (["hololens-000"] if Path(args.data, "hololens-000").is_dir() else []) + \
        [f"synth-{s}" for s in args.synth]
    with tempfile.TemporaryDirectory(prefix="bench-depth-") as tmp:
        work = Path(args.inputs_cache or tmp)
        for name in names:
            first_synth = not args.no_mesh and (
                (bool(args.synth) and name == f"synth-{args.synth[0]}") or
                (name == "hololens-000" and args.init == "wp-pose"))
            result["sequences"][name] = evaluate(name, args, cfg, first_synth, work)
            if name == "hololens-000":
                result["cvd_s_per_frame"] = result["sequences"][name]["cvd_s_per_frame"]
                result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    seqs = result["sequences"].values()
    for key in ("absrel", "delta125", "temporal_consistency"):
        for kind in ("init", "cvd"):
            result[f"{key}_{kind}"] = float(np.mean([s[f"{key}_{kind}"] for s in seqs]))
    result["logrmse_cvd"] = float(np.mean([s["logrmse_cvd"] for s in seqs]))
    chamfer = [s["mesh_chamfer_cm"] for s in seqs if "mesh_chamfer_cm" in s]
    if chamfer:
        result["mesh_chamfer_cm"] = chamfer[0]
    result["cvd_beats_init_every_sequence"] = all(
        s["absrel_cvd"] < s["absrel_init"] and s["delta125_cvd"] > s["delta125_init"] for s in seqs)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, s in result["sequences"].items():
            print(f"{name}: absrel {s['absrel_init']:.4f} -> {s['absrel_cvd']:.4f}, "
                  f"d1.25 {s['delta125_init']:.4f} -> {s['delta125_cvd']:.4f}, "
                  f"{s['cvd_s_per_frame']:.2f} s/frame")


if __name__ == "__main__":
    main()
