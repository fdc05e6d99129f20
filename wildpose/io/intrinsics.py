"""Camera calibration: parsing from the command line or a file, validation, and the effect
of resizing and cropping on pinhole intrinsics.

Intrinsics are ``[4] = (fx, fy, cx, cy)`` in pixels of the image they belong to, pixel
centres at integer coordinates (see docs/conventions.md). Distortion coefficients are in
OpenCV order ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]])``.

Accepted inputs of :func:`parse_intrinsics`:

- values: ``fx fy cx cy`` (each string may itself hold several numbers separated by
  spaces or commas), optionally followed by distortion coefficients;
- a ``.txt`` file with the same numbers, or a 3x3 camera matrix ``K`` (e.g. a
  ``K.txt``), or a 3x4 projection matrix ``P = K [I | t]`` on the first line (e.g. KITTI
  ``calib.txt``, one matrix per camera, optionally labelled ``P0: ...``: the first is used).
  ``#`` starts a comment;
- a ``.json`` / ``.yaml`` / ``.yml`` file with keys ``fx, fy, cx, cy``, optional
  ``distortion`` (or ``dist_coeffs``) and optional ``width`` and ``height`` of the image the
  calibration belongs to;
- the same files holding a 3x3 camera matrix instead (``camera_matrix``, ``K`` or
  ``cameraMatrix``; optional ``distortion_coefficients``, ``D`` or ``distCoeffs``;
  ``image_width`` / ``image_height``): ROS ``camera_info`` YAML (matrices as ``{rows, cols,
  data}``) and OpenCV ``FileStorage`` YAML (``%YAML:1.0``, ``!!opencv-matrix``), as written
  by ``camera_calibration`` and ``cv2.calibrateCamera`` tutorials.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError, MissingInputError

__all__ = ["Calibration", "AutoIntrinsics", "auto_intrinsics", "parse_intrinsics", "validate",
           "resize_intrinsics", "intrinsics_for_size", "crop_intrinsics", "centred_calibration",
           "input_intrinsics"]

AUTO_MODES = ("auto", "auto-pp")
"""The words that ask for unknown intrinsics: estimated from the video (``auto``: the focal
length, principal point at the image centre; ``auto-pp``: also the principal point)."""


@dataclass(frozen=True)
class AutoIntrinsics:
    """Unknown intrinsics, estimated from the video: square pixels, the focal length (and
    with ``principal_point`` the principal point, else the image centre), started from
    ``fov_hint_deg`` (horizontal field of view) when given, else found by a sweep."""

    principal_point: bool = False
    fov_hint_deg: float | None = None

    def __post_init__(self):
        if self.fov_hint_deg is not None and not 1.0 <= float(self.fov_hint_deg) <= 170.0:
            raise InputError(f"the field-of-view hint must be between 1 and 170 degrees, got {self.fov_hint_deg}")

    @property
    def mode(self) -> str:
        return AUTO_MODES[1] if self.principal_point else AUTO_MODES[0]


def auto_intrinsics(value, fov_hint_deg: float | None = None) -> AutoIntrinsics | None:
    """An :class:`AutoIntrinsics` when ``value`` asks for it (an AutoIntrinsics, or the word
    ``auto`` / ``auto-pp``, alone or as a one-element list), else None. A ``fov_hint_deg``
    without such a value is an error: the hint only starts an estimate."""
    if isinstance(value, AutoIntrinsics):
        return value if fov_hint_deg is None else AutoIntrinsics(value.principal_point, fov_hint_deg)
    word = value[0] if isinstance(value, (list, tuple)) and len(value) == 1 else value
    if isinstance(word, str) and word.strip().lower() in AUTO_MODES:
        return AutoIntrinsics(word.strip().lower() == AUTO_MODES[1], fov_hint_deg)
    if fov_hint_deg is not None:
        raise InputError("a field-of-view hint (--fov-hint) needs --intrinsics auto or auto-pp")
    return None


def centred_calibration(size: tuple[int, int], focal: float) -> "Calibration":
    """A pinhole camera of an (H, W) image with square pixels, principal point at the centre."""
    h, w = size
    return Calibration(np.array([focal, focal, (w - 1) / 2.0, (h - 1) / 2.0]), None, (h, w))


def input_intrinsics(working, scale: tuple[float, float], crop: tuple[int, int]) -> np.ndarray:
    """Input-resolution intrinsics [4] of working-resolution ones, for an input resized by
    ``scale = (sy, sx)`` and cropped at ``crop = (top, left)``: the inverse of the
    preprocessing's effect."""
    top, left = crop
    uncropped = crop_intrinsics(working, -top, -left)
    return resize_intrinsics(uncropped, 1.0 / scale[1], 1.0 / scale[0])

# Coefficient counts that cv2.initUndistortRectifyMap accepts.
_DISTORTION_COUNTS = (4, 5, 8, 12, 14)


@dataclass(frozen=True)
class Calibration:
    """A pinhole camera with optional lens distortion.

    intrinsics: [4] float64 (fx, fy, cx, cy) in pixels of the calibrated image.
    distortion: [k] float64 OpenCV coefficients (k in 4, 5, 8, 12, 14), or None for an ideal
        pinhole; all-zero coefficients are stored as None.
    size: (H, W) of the image the calibration belongs to, or None when unknown.
    """

    intrinsics: np.ndarray
    distortion: np.ndarray | None = None
    size: tuple[int, int] | None = None

    def __post_init__(self):
        intr = np.asarray(self.intrinsics, dtype=np.float64).reshape(-1)
        if intr.shape != (4,):
            raise InputError(f"intrinsics need 4 values (fx, fy, cx, cy), got {intr.size}")
        if not np.isfinite(intr).all():
            raise InputError(f"intrinsics are not finite: (fx, fy, cx, cy) = {intr.tolist()}")
        object.__setattr__(self, "intrinsics", intr)
        dist = self.distortion
        if dist is not None:
            dist = np.asarray(dist, dtype=np.float64).reshape(-1)
            if dist.size not in _DISTORTION_COUNTS:
                raise InputError(f"distortion needs {', '.join(map(str, _DISTORTION_COUNTS))} "
                                 f"coefficients (OpenCV order k1 k2 p1 p2 [k3 ...]), "
                                 f"got {dist.size}")
            if not np.isfinite(dist).all():
                raise InputError(f"distortion coefficients are not finite: {dist.tolist()}")
            if not dist.any():
                dist = None
        object.__setattr__(self, "distortion", dist)
        if self.size is not None:
            h, w = (int(s) for s in self.size)
            if h <= 0 or w <= 0:
                raise InputError(f"calibration image size must be positive, got {h}x{w} (HxW)")
            object.__setattr__(self, "size", (h, w))

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix (float64)."""
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def parse_intrinsics(values: list[str] | None = None,
                     file: str | Path | None = None) -> Calibration:
    """Calibration from command-line values or from a file (exactly one of the two).

    See the module docstring for the accepted forms. Raises InputError for a malformed
    input and MissingInputError for a missing file; the result is not yet checked against
    the image (use :func:`validate`).
    """
    if (values is None) == (file is None):
        raise InputError("give the intrinsics either as values (fx fy cx cy) or as a file, "
                         "exactly one of the two")
    if values is not None:
        return _from_numbers(_parse_numbers(" ".join(values), "intrinsics values"),
                             "intrinsics values")
    path = Path(file)
    if not path.is_file():
        raise MissingInputError(f"intrinsics file not found: {path}")
    suffix = path.suffix.lower()
    if suffix in (".json", ".yaml", ".yml"):
        return _from_mapping(path)
    if suffix == ".txt":
        return _from_text(path)
    raise InputError(f"intrinsics file {path}: unsupported extension {suffix!r} "
                     "(use .txt, .json, .yaml or .yml)")


def validate(calib: Calibration, image_size: tuple[int, int]) -> Calibration:
    """Checks a calibration against the input images and returns it with ``size`` set.

    image_size: (H, W) of the input images. Raises InputError for a non-positive focal
    length, a principal point outside the image, or a calibration made
    for another image size.
    """
    h, w = (int(s) for s in image_size)
    fx, fy, cx, cy = calib.intrinsics
    if fx <= 0 or fy <= 0:
        raise InputError(f"focal lengths must be positive, got fx={fx} fy={fy}")
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise InputError(f"principal point (cx={cx}, cy={cy}) lies outside the {h}x{w} (HxW) "
                         "image; are the intrinsics for another resolution or in another order "
                         "(expected fx fy cx cy)?")
    if calib.size is not None and calib.size != (h, w):
        raise InputError(f"the calibration is for {calib.size[0]}x{calib.size[1]} (HxW) images "
                         f"but the input is {h}x{w}; rescale the intrinsics to the input "
                         "resolution")
    return Calibration(calib.intrinsics, calib.distortion, (h, w))


def resize_intrinsics(intrinsics, sx: float, sy: float | None = None):
    """Intrinsics [..., 4] of an image resized by ``sx`` along u and ``sy`` (default ``sx``)
    along v, for resizers that map pixel centres as ``u' = (u + 0.5) * s - 0.5`` (OpenCV's
    cv2.resize, torch ``align_corners=False``). A torch tensor stays a tensor of its dtype;
    anything else becomes a float64 array."""
    sy = sx if sy is None else sy
    torch = sys.modules.get("torch")  # a tensor implies torch is loaded: no import needed here
    if torch is not None and isinstance(intrinsics, torch.Tensor):
        fx, fy, cx, cy = intrinsics.unbind(-1)
        stack = torch.stack
    else:
        fx, fy, cx, cy = np.moveaxis(np.asarray(intrinsics, dtype=np.float64), -1, 0)
        stack = np.stack
    return stack([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5], -1)


def intrinsics_for_size(intrinsics, size_from: tuple[int, int], size_to: tuple[int, int]):
    """:func:`resize_intrinsics` of an image resized from ``(H, W)`` to ``(h, w)``."""
    return resize_intrinsics(intrinsics, size_to[1] / size_from[1], size_to[0] / size_from[0])


def crop_intrinsics(intrinsics, top: int, left: int) -> np.ndarray:
    """Intrinsics [..., 4] of the crop whose top-left pixel is (u, v) = (left, top)."""
    out = np.array(intrinsics, dtype=np.float64)
    out[..., 2] -= left
    out[..., 3] -= top
    return out


def _parse_numbers(text: str, what: str) -> list[float]:
    tokens = [t for t in re.split(r"[\s,;]+", text) if t]
    try:
        return [float(t) for t in tokens]
    except ValueError as exc:
        raise InputError(f"{what}: not a number ({exc})") from None


def _from_numbers(numbers: list[float], what: str) -> Calibration:
    n = len(numbers)
    if n in (9, 12):
        m = np.asarray(numbers).reshape(3, n // 3)
        # A camera (3x3) or projection (3x4) matrix has a zero below fx and a last row
        # (0, 0, 1, ...); read as "fx fy cx cy + 5 or 8 distortion coefficients" that would
        # mean fy = 0, so the two readings cannot be confused.
        if m[1, 0] == 0 and np.array_equal(m[2, :3], [0.0, 0.0, 1.0]):
            if m[0, 1] != 0:
                raise InputError(f"{what}: camera matrices with skew (K[0,1] = {m[0, 1]}) are "
                                 "not supported")
            return Calibration([m[0, 0], m[1, 1], m[0, 2], m[1, 2]])
    if n < 4 or (n > 4 and n - 4 not in _DISTORTION_COUNTS):
        raise InputError(f"{what}: expected fx fy cx cy (4 numbers), optionally followed by "
                         f"{'/'.join(map(str, _DISTORTION_COUNTS))} distortion coefficients, "
                         f"or a 3x3 camera matrix; got {n} numbers")
    return Calibration(numbers[:4], numbers[4:] or None)


def _from_text(path: Path) -> Calibration:
    lines = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            lines.append(line)
    # Labels such as KITTI's "P0:" are dropped; a first line of 12 numbers is a projection
    # matrix on its own (KITTI calib.txt lists one per camera: the first is used).
    lines = [re.sub(r"^[A-Za-z_][\w.]*\s*:", "", ln) for ln in lines]
    first = _parse_numbers(lines[0], f"intrinsics file {path}") if lines else []
    text = lines[0] if len(first) == 12 else " ".join(lines)
    return _from_numbers(_parse_numbers(text, f"intrinsics file {path}"),
                         f"intrinsics file {path}")


_MATRIX_KEYS = ("camera_matrix", "K", "cameraMatrix")
_MATRIX_DISTORTION_KEYS = ("distortion_coefficients", "D", "distCoeffs", "dist_coeffs", "distortion")


def _from_mapping(path: Path) -> Calibration:
    data = _read_mapping(path)
    if not isinstance(data, dict):
        raise InputError(f"intrinsics file {path}: expected a mapping with keys fx, fy, cx, cy "
                         "or a camera matrix")
    if not any(k in data for k in ("fx", "fy", "cx", "cy")) and any(k in data for k in _MATRIX_KEYS):
        data = _from_camera_matrix(data, path)
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(f"intrinsics file {path}: missing key(s) {', '.join(missing)} "
                         f"(or a 3x3 camera matrix under {' / '.join(_MATRIX_KEYS)})")
    if "distortion" in data and "dist_coeffs" in data:
        raise InputError(f"intrinsics file {path}: give either 'distortion' or 'dist_coeffs', "
                         "not both")
    dist = data.get("distortion", data.get("dist_coeffs"))
    if ("width" in data) != ("height" in data):
        raise InputError(f"intrinsics file {path}: give both width and height, or neither")
    try:
        intr = [float(data[k]) for k in ("fx", "fy", "cx", "cy")]
        dist = None if dist is None else [float(d) for d in np.ravel(dist)]
        size = (int(data["height"]), int(data["width"])) if "width" in data else None
    except (TypeError, ValueError) as exc:
        raise InputError(f"intrinsics file {path}: not a number ({exc})") from None
    try:
        return Calibration(intr, dist, size)
    except InputError as exc:
        raise InputError(f"intrinsics file {path}: {exc}") from None


def _read_mapping(path: Path):
    text = path.read_text()
    if text.lstrip().startswith("%YAML") or "!!opencv-matrix" in text:
        return _read_file_storage(path)
    try:
        return json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"intrinsics file {path}: cannot parse ({exc})") from None


def _read_file_storage(path: Path) -> dict:
    """An OpenCV FileStorage file's top-level matrices and numbers as a mapping."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise InputError(f"intrinsics file {path}: not a readable OpenCV YAML ({exc})") from None
    try:
        root, out = fs.root(), {}
        for key in root.keys():
            node = root.getNode(key)
            if node.isMap() or node.type() == cv2.FILE_NODE_NONE:
                value = node.mat()
                if value is not None:
                    out[key] = value
            elif node.isReal() or node.isInt():
                out[key] = node.real()
            elif node.isSeq():
                out[key] = [node.at(i).real() for i in range(node.size())]
        return out
    finally:
        fs.release()


def _from_camera_matrix(data: dict, path: Path) -> dict:
    """fx, fy, cx, cy (+ distortion, width, height) from a ROS / OpenCV camera-matrix layout."""
    def numbers(value) -> np.ndarray:
        if isinstance(value, dict):  # ROS: {rows, cols, data}
            value = value.get("data")
        try:
            return np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"intrinsics file {path}: the camera matrix is not numbers") from None

    K = numbers(next(data[k] for k in _MATRIX_KEYS if k in data))
    if K.size != 9:
        raise InputError(f"intrinsics file {path}: the camera matrix has {K.size} values, "
                         "a 3x3 matrix has 9")
    K = K.reshape(3, 3)
    out = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    dist_key = next((k for k in _MATRIX_DISTORTION_KEYS if k in data), None)
    if dist_key is not None:
        dist = numbers(data[dist_key])
        if dist.size and np.any(dist != 0):
            out["distortion"] = dist
    if "image_width" in data or "image_height" in data:
        out["width"], out["height"] = data.get("image_width"), data.get("image_height")
    elif "width" in data or "height" in data:
        out["width"], out["height"] = data.get("width"), data.get("height")
    for k in ("width", "height"):
        if k in out and out[k] is None:
            del out[k]
    return out
