"""Check that a code change leaves the outputs unchanged: produce the outputs of a fixed set of
runs with one checkout, then compare two such output trees file by file.

    python3 scripts/compare_outputs.py produce --code /tmp/base --out /tmp/ref
    python3 scripts/compare_outputs.py produce --code . --out /tmp/new
    python3 scripts/compare_outputs.py compare /tmp/ref /tmp/new [--atol 1e-6]

The runs: the built-in example (wp-synth scene, then wp-depth with mesh and exports, as
scripts/example.sh), wp-pose on a real video folder (first 60 frames) and wp-pose on two
generated scenes. `compare` checks every trajectory (.tum), mask and depth file (png, npy, npz)
and every other numeric text file to a float tolerance, the counts in each run.json exactly,
and lists files present on one side only.
Exit code 0 when all compared files agree, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

REAL_VIDEO = Path("/work/shared/data/hololens-000")  # default of --real-video

# (name, [(module, args)]); "{out}" is replaced by the run's folder, "{real}" by --real-video.
RUNS = [
    ("example", [
        ("wildpose.cli.synth", "--motion handheld --dynamic 3 --coverage 0.25 --frames 40 --seed 7 "
                               "--height 240 --width 320 --out {out}/scene --overwrite"),
        ("videodepth.cli", "{out}/scene --intrinsics {out}/scene/intrinsics.txt --out {out}/result "
                           "--mesh --export colmap,nerfstudio --overwrite"),
    ]),
    ("real60", [
        ("wildpose.cli.pose", "{real}/rgb --intrinsics {real}/K.txt --max-frames 60 "
                              "--out {out}/result --overwrite"),
    ]),
    ("synth1", [
        ("wildpose.cli.synth", "--motion handheld --dynamic 2 --frames 48 --seed 1 --height 192 --width 256 "
                               "--out {out}/scene --overwrite"),
        ("wildpose.cli.pose", "{out}/scene --intrinsics {out}/scene/intrinsics.txt --out {out}/result --overwrite"),
    ]),
    ("synth2", [
        ("wildpose.cli.synth", "--motion orbital --dynamic 3 --frames 48 --seed 2 --height 192 --width 256 "
                               "--out {out}/scene --overwrite"),
        ("wildpose.cli.pose", "{out}/scene --intrinsics {out}/scene/intrinsics.txt --out {out}/result --overwrite"),
    ]),
]

# Files that record the run rather than its result (timings, versions, paths; report.html
# shows the timings).
SKIP_SUFFIXES = {".mp4", ".json", ".log", ".ply", ".bin", ".db", ".html"}


def produce(code: Path, out: Path, only: list[str] | None, real: Path) -> int:
    env = dict(os.environ, PYTHONPATH=str(code.resolve()))
    for name, steps in RUNS:
        if only and name not in only:
            continue
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        for module, args in steps:
            cmd = [sys.executable, "-m", module, *args.format(out=folder, real=real).split()]
            t0 = time.perf_counter()
            r = subprocess.run(cmd, env=env, cwd=code, capture_output=True, text=True)
            print(f"{name}: {module} rc={r.returncode} {time.perf_counter() - t0:.1f}s", flush=True)
            (folder / f"{module}.log").write_text(r.stdout + r.stderr)
            if r.returncode != 0:
                print(r.stderr[-2000:], file=sys.stderr)
                return 1
    return 0


def _load(path: Path):
    import numpy as np

    s = path.suffix
    if s == ".npy":
        return {"": np.load(path)}
    if s == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    if s in (".png", ".jpg", ".exr", ".tif"):
        import cv2

        return {"": cv2.imread(str(path), cv2.IMREAD_UNCHANGED)}
    if s in (".tum", ".txt", ".csv", ".obj"):
        rows = []
        for line in path.read_text().splitlines():
            parts = line.replace(",", " ").split()
            try:
                rows.append([float(p) for p in parts])
            except ValueError:
                rows.append(parts)
        return {"": rows}
    return {"": path.read_bytes()}


def _max_diff(a, b) -> float:
    """Largest absolute difference, inf when shapes, types or non-numeric contents differ."""
    import numpy as np

    if isinstance(a, bytes) or isinstance(b, bytes):
        return 0.0 if a == b else float("inf")
    if isinstance(a, list):
        if len(a) != len(b):
            return float("inf")
        worst = 0.0
        for ra, rb in zip(a, b):
            if len(ra) != len(rb):
                return float("inf")
            for x, y in zip(ra, rb):
                if isinstance(x, str) or isinstance(y, str):
                    if x != y:
                        return float("inf")
                else:
                    worst = max(worst, abs(x - y))
        return worst
    if a is None or b is None:
        return 0.0 if a is b else float("inf")
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return float("inf")
    if a.size == 0:
        return 0.0
    if a.dtype.kind in "fc":
        same_nan = np.isnan(a) == np.isnan(b)
        if not same_nan.all():
            return float("inf")
        fin = ~np.isnan(a)
        return float(np.abs(a[fin].astype(np.float64) - b[fin].astype(np.float64)).max()) if fin.any() else 0.0
    if a.dtype.kind in "iub":
        return float(np.abs(a.astype(np.int64) - b.astype(np.int64)).max())
    return 0.0 if (a == b).all() else float("inf")


def compare(ref: Path, new: Path, atol: float) -> int:
    files_a = {p.relative_to(ref) for p in ref.rglob("*") if p.is_file() and p.suffix not in SKIP_SUFFIXES}
    files_b = {p.relative_to(new) for p in new.rglob("*") if p.is_file() and p.suffix not in SKIP_SUFFIXES}
    bad = 0
    for rel in sorted(files_a ^ files_b):
        print(f"ONLY IN {'ref' if rel in files_a else 'new'}: {rel}")
        bad += 1
    exact = 0
    for rel in sorted(files_a & files_b):
        try:
            da, db = _load(ref / rel), _load(new / rel)
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            print(f"UNREADABLE {rel}: {e}")
            bad += 1
            continue
        if da.keys() != db.keys():
            print(f"DIFF {rel}: arrays {sorted(da)} vs {sorted(db)}")
            bad += 1
            continue
        worst = max((_max_diff(da[k], db[k]) for k in da), default=0.0)
        if worst > atol:
            print(f"DIFF {rel}: max |a-b| = {worst:.3g}")
            bad += 1
        elif worst == 0.0:
            exact += 1
        else:
            print(f"close {rel}: max |a-b| = {worst:.3g}")
    for rel in sorted(p.relative_to(ref) for p in ref.rglob("run.json")):
        if not (new / rel).exists():
            continue
        ca = json.loads((ref / rel).read_text()).get("counts")
        cb = json.loads((new / rel).read_text()).get("counts")
        if ca != cb:
            print(f"DIFF {rel}: counts {ca} vs {cb}")
            bad += 1
    n = len(files_a & files_b)
    print(f"{n} files compared, {exact} bit-identical, {bad} differing or missing (atol {atol:g})")
    return 0 if bad == 0 else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("produce", help="run the fixed set of commands with one checkout")
    p.add_argument("--code", type=Path, required=True, help="checkout to run (becomes PYTHONPATH)")
    p.add_argument("--out", type=Path, required=True, help="folder for the outputs")
    p.add_argument("--only", nargs="+", choices=[n for n, _ in RUNS], help="run only these")
    p.add_argument("--real-video", type=Path, default=REAL_VIDEO,
                   help="folder with rgb/ and K.txt of a real video (default: %(default)s)")
    c = sub.add_parser("compare", help="compare two output trees")
    c.add_argument("ref", type=Path)
    c.add_argument("new", type=Path)
    c.add_argument("--atol", type=float, default=1e-6, help="largest accepted absolute difference")
    a = ap.parse_args()
    if a.cmd == "produce":
        return produce(a.code, a.out, a.only, a.real_video)
    return compare(a.ref, a.new, a.atol)


if __name__ == "__main__":
    sys.exit(main())
