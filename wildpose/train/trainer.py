"""The paper's three-stage training curriculum for the learned update operator and the
motion-mask detector (supplement, "Additional Training Details").

- ``static``: the adapters and the update operator, on static clips, losses on pose, induced
  flow and residual (Adam, lr 1.5e-3, batch 3, 200K iterations in the paper);
- ``dynamic``: the same modules fine-tuned on static and dynamic clips with the annotated
  masks in the BA weights (lr 1e-4, batch 3, 100K);
- ``mask``: the mask head alone, operator frozen, its masks in the BA weights, losses on pose
  and mask BCE (lr 5e-3, batch 8, 15K).

Every stage: 15 unrolled iterations weighted gamma^(15 - k), gamma 0.9; gradient norm
clipped at 2.5; DROID-SLAM's one-cycle schedule shape (1 % linear warm-up, then linear decay).
A run folder holds ``state.pt`` (weights, optimiser, schedule and step, for ``resume``),
``wildpose.pth`` (the networks in the public release's layout, ``{'model_state_dict': ...}``,
which ``--frontend learned --weights`` and the release's own loader read) and
``log.jsonl`` (one line of losses and metrics per step). Each clip is seeded by (seed, step,
clip), so a resumed run continues exactly as an uninterrupted one, with or without clip
workers.
"""

from __future__ import annotations

import json
import logging
import math
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import torch

from ..ba import BAConfig
from ..errors import InputError, OutputExistsError
from ..frontend.learned import LearnedFrontendConfig, learned_frontend
from ..io.atomic import atomic_open, atomic_write_text
from ..nets import MASt3RBackbone, WildPoseConfig, WildPoseNet, save_checkpoint
from ..runtime import progress_bar
from .clips import ClipFeed, make_clip
from .config import TrainConfig
from .losses import flow_loss, iteration_weights, mask_loss, pose_loss, residual_loss
from .unroll import clip_graph, unroll

__all__ = ["train", "clip_loss", "validate", "run_net_config"]

log = logging.getLogger(__name__)


def clip_loss(operator, masker, clip, cfg: TrainConfig) -> tuple[torch.Tensor, dict]:
    """The stage's loss of one clip, summed over the unrolled iterations with their
    weights, and the last iteration's metrics."""
    stage = cfg.stage_def()
    ii, jj = clip_graph(clip, cfg.graph)
    out = unroll(operator, masker, clip, ii, jj, cfg.iters, stage.mask_mode,
                 ba=BAConfig(iterations=2))
    gt_static = clip.static[ii, jj]
    total = clip.images.new_zeros(())
    metrics: dict = {}
    for k, wk in enumerate(iteration_weights(cfg.iters, cfg.gamma)):
        lp, metrics_p = pose_loss(out.poses[k], clip.poses, ii, jj)
        term = cfg.w_pose * lp
        if stage.flow_losses:
            lf, metrics_f = flow_loss(out.poses[k], out.disps[k], clip.poses, clip.disps,
                                      clip.intrinsics, ii, jj)
            lr_ = residual_loss(out.targets[k], out.coords[k], out.valid[k])
            term = term + cfg.w_flow * lf + cfg.w_residual * lr_
            metrics_p.update(metrics_f, residual=float(lr_.detach()))
        if out.masks and clip.has_masks:
            lm = mask_loss(out.masks[k], gt_static)
            term = term + cfg.w_mask * lm
            metrics_p["mask_bce"] = float(lm.detach())
        total = total + wk * term
        metrics = metrics_p
    metrics["edges"] = int(ii.numel())
    return total, metrics


VAL_STEP = 2 ** 40
"""The step number that seeds the held-out clips: no training step has it."""


def validate(operator, masker, clips, cfg: TrainConfig) -> dict:
    """Mean last-iteration errors of the stage on ``clips``, without gradients."""
    rows = []
    with torch.no_grad():
        for clip in clips:
            rows.append(clip_loss(operator, masker, clip, cfg)[1])
    out = {"val_rot_deg": sum(r["rot_deg"] for r in rows) / len(rows),
           "val_trans": sum(r["trans"] for r in rows) / len(rows), "val_clips": len(rows)}
    if "flow_px" in rows[0]:
        out["val_flow_px"] = sum(r["flow_px"] for r in rows) / len(rows)
    return out


def run_net_config(out: str | Path) -> WildPoseConfig:
    """The network sizes of the run in ``out`` (from its ``state.pt``), to rebuild the
    networks before :func:`train` resumes it."""
    path = Path(out) / "state.pt"
    if not path.is_file():
        raise InputError(f"nothing to resume: {path} does not exist")
    return WildPoseConfig.from_dict(torch.load(path, map_location="cpu", weights_only=True)["net_config"])


def _set_trainable(net: WildPoseNet, trains: tuple[str, ...]) -> list[torch.nn.Parameter]:
    params = []
    for name, module in net.named_children():
        on = name in trains
        module.requires_grad_(on)
        if on:
            params += list(module.parameters())
    return params


def _truncate_log(path: Path, step: int) -> None:
    """Drop the log lines of steps after ``step`` (logged by a run killed before it saved
    them), so that the resumed run's lines follow on without repeats."""
    if path.is_file():
        lines = [x for x in path.read_text().splitlines() if x.strip()]
        keep = [x for x in lines if json.loads(x)["step"] <= step]
        if len(keep) < len(lines):
            atomic_write_text(path, "".join(x + "\n" for x in keep))


def _schedule(optimizer, cfg: TrainConfig):
    """DROID-SLAM's one-cycle shape: linear warm-up over the first 1 % of the steps (at
    least one), then linear decay to zero at the last."""
    warm = max(1, round(0.01 * cfg.steps))

    def factor(s: int) -> float:
        if s < warm:
            return (s + 1) / warm
        return max(0.0, (cfg.steps - s) / max(1, cfg.steps - warm))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def train(net: WildPoseNet, backbone: MASt3RBackbone, source, out: str | Path,
          cfg: TrainConfig, device: str = "cpu", resume: bool = False,
          progress: bool = True) -> dict:
    """Train ``net`` (in place) for ``cfg.steps`` optimiser steps on clips drawn from
    ``source`` (:class:`~wildpose.train.clips.SynthClips` or
    :class:`~wildpose.train.clips.FolderClips`); see the module docstring for ``out``.

    ``resume`` continues the run in ``out`` from its ``state.pt`` (its stage and step
    count must agree with ``cfg``); without it, ``out`` must be new or empty.
    Returns the last step's metrics.
    """
    stage = cfg.stage_def()
    out = Path(out)
    state_path = out / "state.pt"
    if resume and not state_path.is_file():
        raise InputError(f"nothing to resume: {state_path} does not exist")
    if not resume and out.exists() and any(out.iterdir()):
        raise OutputExistsError(f"{out} is not empty: resume the run in it (--resume) or "
                                f"choose a new folder")
    lr = cfg.lr or stage.lr
    batch = cfg.batch or stage.batch
    params = _set_trainable(net, stage.trains)
    # bfloat16 autocast on CUDA: float16 would need loss scaling to keep small gradients.
    operator, masker = learned_frontend(backbone, net, device, LearnedFrontendConfig(
        checkpoint=cfg.checkpoint, precision="bfloat16"))
    out.mkdir(parents=True, exist_ok=True)
    net.train()
    optimizer = torch.optim.Adam(params, lr=lr)
    scheduler = _schedule(optimizer, cfg)
    step = 0
    if resume:
        saved = torch.load(state_path, map_location="cpu", weights_only=True)
        if saved["stage"] != cfg.stage or saved["steps"] != cfg.steps:
            raise InputError(f"{state_path} is a {saved['stage']!r} run of {saved['steps']} steps; "
                             f"resume it with the same stage and steps")
        if any(k.startswith(("flow_adapter.", "mask_head.")) for k in saved["net"]):
            raise InputError(f"{state_path} holds the networks in this project's pre-release key "
                             f"layout; start a new run from its wildpose.pth (--init)")
        net.load_state_dict(saved["net"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        step = saved["step"]
        _truncate_log(out / "log.jsonl", step)

    def save():
        obj = {"net": net.state_dict(), "optimizer": optimizer.state_dict(),
               "scheduler": scheduler.state_dict(), "step": step, "stage": cfg.stage,
               "steps": cfg.steps, "config": asdict(cfg), "net_config": net.config.to_dict()}
        with atomic_open(state_path) as f:
            torch.save(obj, f)
        save_checkpoint(net, out / "wildpose.pth", overwrite=True)

    metrics: dict = {}
    saved_step = step
    val = [make_clip(source, replace(cfg.clip, augment=False), cfg.seed, VAL_STEP, k).to(device)
           for k in range(cfg.val_clips)]

    def log_validation(logf):
        if val:
            logf.write(json.dumps({"step": step, **validate(operator, masker, val, cfg)}) + "\n")
            logf.flush()

    bar = progress_bar(progress, cfg.steps, f"wp-train {cfg.stage}", unit="step")
    bar.update(step)
    updating = False  # between the first parameter update of a step and its count
    try:
        with (out / "log.jsonl").open("a") as logf, \
                ClipFeed(source, cfg.clip, cfg.seed, batch, cfg.workers) as feed:
            if step == 0:
                log_validation(logf)
            while step < cfg.steps:
                t0 = time.perf_counter()
                optimizer.zero_grad(set_to_none=True)
                total, used = 0.0, 0
                for clip in feed.clips(step):
                    loss, metrics = clip_loss(operator, masker, clip.to(device), cfg)
                    if not torch.isfinite(loss):  # one bad clip must not end a long run
                        log.warning("step %d: non-finite loss on a clip; it is left out", step + 1)
                        continue
                    (loss / batch).backward()
                    total += float(loss.detach()) / batch
                    used += 1
                grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad))
                updating = True
                if used and math.isfinite(grad_norm):
                    optimizer.step()
                    scheduler.step()
                else:
                    if used:
                        log.warning("step %d: non-finite gradient; the step is skipped", step + 1)
                    with warnings.catch_warnings():  # the schedule follows the step count
                        warnings.filterwarnings("ignore", "Detected call of `lr_scheduler.step")
                        scheduler.step()
                step += 1
                updating = False
                metrics = {"step": step, "loss": total, "grad_norm": grad_norm,
                           "lr": scheduler.get_last_lr()[0], "clips": used, **metrics,
                           "seconds": time.perf_counter() - t0}
                logf.write(json.dumps(metrics) + "\n")
                logf.flush()
                bar.set_postfix(loss=f"{total:.3g}", rot=f"{metrics.get('rot_deg', float('nan')):.2f}deg")
                bar.update(1)
                if step % cfg.save_every == 0 or step == cfg.steps:
                    save()
                    saved_step = step
                if step % cfg.val_every == 0 or step == cfg.steps:
                    log_validation(logf)
    except BaseException:
        # Ctrl-C, SIGTERM (a preempted job) or an error: keep the finished steps for resume,
        # unless it struck while the parameters were being updated.
        if step > saved_step and not updating:
            save()
        raise
    finally:
        bar.close()
    net.eval()
    return metrics

