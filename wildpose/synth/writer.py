"""Writes a synthetic sequence to disk in the TUM RGB-D layout (plus masks and video).

Layout of the output folder::

    rgb/<t>.png          RGB frames (8-bit PNG), t = timestamp with 6 decimals
    depth/<t>.png        depth, uint16, value / 5000 = metres, 0 = missing
    masks/<t>.png        dynamic mask, uint8, 255 = pixel of a moving object
    object_ids/<t>.png   object ids, uint16 (0 = background)
    rgb.txt, depth.txt   "timestamp path" lines (TUM)
    groundtruth.txt      "timestamp tx ty tz qx qy qz qw", camera-to-world (TUM)
    intrinsics.txt       "fx fy cx cy" in pixels
    rgb.mp4              the RGB frames as video ('mp4v'), checked by reading it back
    info.json            the config and summary numbers

The folder is built under a temporary name beside the target and renamed at the end.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np

from wildpose.io.folders import OutputFolder
from wildpose.io.outputs import tum_lines
from wildpose.synth.sequence import SynthSequence

DEPTH_SCALE = 5000.0


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """``[H, W]`` metres -> uint16 at scale 5000; depth beyond 13.1 m (65535 / 5000) and
    missing depth become 0 (missing)."""
    q = np.rint(depth.astype(np.float64) * DEPTH_SCALE)
    return np.where((q > 0) & (q <= 65535), q, 0).astype(np.uint16)


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"OpenCV could not write {path}")


def write_video(path: Path, rgb: np.ndarray, fps: float) -> None:
    """Writes ``[N, H, W, 3]`` uint8 RGB as an mp4 ('mp4v') and checks it reads back."""
    n, h, w = rgb.shape[:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write mp4 video {path}")
    for frame in rgb:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    cap = cv2.VideoCapture(str(path))
    frames = 0
    while cap.read()[0]:
        frames += 1
    cap.release()
    if frames != n:
        raise OSError(f"{path}: wrote {n} frames but {frames} read back")


def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_tum(seq: SynthSequence, out_dir: str | Path, overwrite: bool = False,
              video: bool = True, config=None, inputs=()) -> Path:
    """Writes ``seq`` to ``out_dir`` (see the module docstring for the layout).

    Args:
        seq: the sequence.
        out_dir: output folder; refused if it exists unless ``overwrite``.
        overwrite: replace an existing output folder.
        video: also write ``rgb.mp4``.
        config: the :class:`SceneConfig` to record in info.json (optional).
        inputs: paths the sequence was made from (a composite's source), which ``out_dir``
            must not be or hold.

    Returns:
        The output folder.
    """
    out = Path(out_dir)
    with OutputFolder(out, overwrite=overwrite, marker="info.json", inputs=inputs) as tmp:
        for sub in ("rgb", "depth", "masks", "object_ids"):
            (tmp / sub).mkdir(parents=True)
        names = [f"{t:.6f}.png" for t in seq.timestamps]
        for k, name in enumerate(names):
            _imwrite(tmp / "rgb" / name, seq.rgb[k][..., ::-1])
            _imwrite(tmp / "depth" / name, depth_to_png16(seq.depth[k]))
            _imwrite(tmp / "masks" / name, seq.dynamic_mask[k].astype(np.uint8) * 255)
            _imwrite(tmp / "object_ids" / name, np.clip(seq.object_ids[k], 0, None).astype(np.uint16))
        for sub, title in (("rgb", "color images"), ("depth", "depth maps")):
            lines = [f"# {title}", "# timestamp filename"]
            lines += [f"{t:.6f} {sub}/{n}" for t, n in zip(seq.timestamps, names)]
            (tmp / f"{sub}.txt").write_text("\n".join(lines) + "\n")
        gt = ["# ground truth trajectory (camera-to-world)", "# timestamp tx ty tz qx qy qz qw"]
        (tmp / "groundtruth.txt").write_text("\n".join(gt + tum_lines(seq.timestamps, seq.c2w)) + "\n")
        (tmp / "intrinsics.txt").write_text("# fx fy cx cy (pixels)\n"
                                            + " ".join(f"{x:.6f}" for x in seq.intrinsics) + "\n")
        if video:
            span = seq.timestamps[-1] - seq.timestamps[0] if len(seq) > 1 else 0.0
            fps = (len(seq) - 1) / span if span > 0 else 30.0
            write_video(tmp / "rgb.mp4", seq.rgb, fps)
        info = {"config": _jsonable(config) if config is not None else None,
                "info": _jsonable(seq.info),
                "objects": [{"id": k + 1, "role": o.role, "kind": o.prim.kind,
                             "size": o.prim.size.tolist()} for k, o in enumerate(seq.scene.objects)]}
        (tmp / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    return out
