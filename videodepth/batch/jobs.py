"""What a batch is made of, without Ray: the jobs (one per video), the bookkeeping file
``DIR/manifest.jsonl`` and the test of whether a video's output folder is complete.

A video's output folder is complete when it holds its stage's marker: ``depth_run.json``
for wp-depth, ``run.json`` for wp-pose. Both commands build the folder under a temporary
sibling name and rename it into place only when every file is written, and the marker is
the last file they write, so a folder with its marker is whole; anything else (no folder,
a pose-only folder for the depth stage) is run again.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from wildpose.errors import InputError, MissingInputError
from wildpose.io.atomic import atomic_write_text
from wildpose.io.frames import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS

__all__ = ["Job", "Ledger", "STAGES", "MARKERS", "expand_inputs", "read_input_manifest",
           "is_complete", "remove_partial_folders", "record_of_complete", "plan"]

STAGES = ("pose", "depth")
# The file each stage writes last into its output folder (module docstring).
MARKERS = {"pose": "run.json", "depth": "depth_run.json"}
MANIFEST_KEYS = ("input", "intrinsics", "out", "options")


@dataclass
class Job:
    """One video of a batch.

    Attributes:
        input: the video file, image folder or TUM folder.
        output: its output folder (``DIR/<name>`` unless a manifest line names another).
        intrinsics: the values of wp-depth's ``--intrinsics``: ``fx fy cx cy`` or one
            calibration file.
        options: extra wp-depth / wp-pose arguments for this video alone.
        action: ``"module:function"`` that runs the job in a worker (the CLI stages by
            default; wp-eval supplies its own); it returns the record's fields.
        params: keyword arguments of ``action`` besides the job.
        cwd: the folder relative paths (in ``options``) are taken from; the worker runs
            the job there when it exists on its node.
    """

    input: str
    output: Path
    intrinsics: list[str] = field(default_factory=list)
    options: list[str] = field(default_factory=list)
    action: str = "videodepth.batch.task:run_stage"
    params: dict = field(default_factory=dict)
    cwd: str | None = None

    @property
    def name(self) -> str:
        return self.output.name


def _is_image_folder(path: Path) -> bool:
    return (path / "rgb.txt").is_file() or any(
        f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS for f in path.iterdir())


def _natural(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def expand_inputs(paths: Iterable[str | Path]) -> list[Path]:
    """Videos and image folders from the command line's inputs.

    A file is one video (whatever its suffix: a file that is not a readable video fails its
    own job). A folder that holds images or ``rgb.txt`` is one image folder; any other
    folder is a folder of inputs, and its videos and image folders (natural order) are
    taken, its other files ignored.

    Raises:
        MissingInputError: an input does not exist.
        InputError: a folder holds no video and no image folder.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise MissingInputError(f"input not found: {p}")
        if p.is_file() or _is_image_folder(p):
            found.append(p)
            continue
        inside = [c for c in sorted(p.iterdir(), key=_natural) if not c.name.startswith(".") and (
            (c.is_file() and c.suffix.lower() in VIDEO_EXTENSIONS) or (c.is_dir() and _is_image_folder(c)))]
        if not inside:
            raise InputError(f"folder {p} holds no video ({', '.join(VIDEO_EXTENSIONS)}), no image "
                             "folder and no TUM folder (rgb.txt)")
        found.extend(inside)
    return found


def read_input_manifest(path: str | Path) -> list[dict]:
    """The lines of a ``--manifest`` file: ``{"input": ..., "intrinsics": [fx, fy, cx, cy]
    or a file, "out": optional folder, "options": optional list of wp-depth arguments}``.
    Relative paths are taken from the manifest's folder."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"manifest not found: {path}")
    entries = []
    for no, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path} line {no}"
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(f"{where} is not JSON: {e}") from None
        if not isinstance(entry, dict) or "input" not in entry:
            raise InputError(f"{where}: expected an object with an \"input\"")
        unknown = sorted(set(entry) - set(MANIFEST_KEYS))
        if unknown:
            raise InputError(f"{where}: unknown key(s) {unknown}; a line holds {list(MANIFEST_KEYS)}")
        options = entry.get("options", [])
        if not (isinstance(options, list) and all(isinstance(o, str) for o in options)):
            raise InputError(f"{where}: \"options\" must be a list of strings")
        intr = entry.get("intrinsics")
        if isinstance(intr, str):
            intr = str(path.parent / intr)
        elif intr is not None and not isinstance(intr, list):
            raise InputError(f"{where}: \"intrinsics\" must be [fx, fy, cx, cy] or a file name")
        entries.append({"input": str(path.parent / entry["input"]), "intrinsics": intr,
                        "out": entry.get("out"), "options": options, "where": where})
    if not entries:
        raise InputError(f"manifest {path} lists no video")
    return entries


def is_complete(output: Path, stage: str) -> bool:
    """Whether ``output`` is a whole output folder of ``stage`` (module docstring)."""
    return (Path(output) / MARKERS[stage]).is_file()


def record_of_complete(output: Path, stage: str) -> dict:
    """The record fields of a complete output folder that no ledger line describes."""
    info = json.loads((Path(output) / MARKERS[stage]).read_text())
    if stage == "depth":
        frames = info.get("pose_frames")
    else:
        frames = info.get("counts", {}).get("frames")
    return {"frames": frames, "seconds": info.get("timings_s", {}).get("total")}


def remove_partial_folders(output: Path) -> list[Path]:
    """Delete the temporary folders that an ended run left beside ``output``: the whole
    folder's (``.<name>.partial-*``, ``.<name>.old-*``) and the pose stage's inside that
    (``..<name>.partial-*``). Call it only when no run on ``output`` is in progress."""
    output = Path(output)
    if not output.parent.is_dir():
        return []
    pattern = re.compile(rf"^\.\.?{re.escape(output.name)}\.(partial|old)-")
    removed = [e for e in output.parent.iterdir() if pattern.match(e.name) and e.is_dir()]
    for e in removed:
        shutil.rmtree(e, ignore_errors=True)
    return removed


class Ledger:
    """``DIR/manifest.jsonl``: one JSON line per video with ``input``, ``output``,
    ``status`` (``done`` | ``failed`` | ``pending``), ``error``, ``seconds``, ``frames``,
    ``node``. The whole file is replaced atomically (temporary file, rename) at most every
    ``interval_s`` seconds and on :meth:`flush` with ``force``, so a reader or a crash sees
    either the previous or the new state, never a half-written line."""

    FIELDS = ("input", "output", "status", "error", "seconds", "frames", "node")  # the first three: the job

    def __init__(self, path: str | Path, interval_s: float = 1.0):
        self.path = Path(path)
        self.interval_s = interval_s
        self.records: dict[str, dict] = {}
        self._written = 0.0
        self._dirty = False
        if self.path.is_file():
            for no, line in enumerate(self.path.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                    self.records[rec["output"]] = rec
                except (json.JSONDecodeError, KeyError, TypeError):
                    raise InputError(f"{self.path} line {no} is not a record of wp-batch; "
                                     "choose another --out or remove the file") from None

    def key(self, output: Path) -> str:
        """How a record names ``output``: relative to the ledger's folder when inside it."""
        output = Path(output).absolute()
        try:
            return str(output.relative_to(self.path.parent.absolute()))
        except ValueError:
            return str(output)

    def get(self, output: Path) -> dict | None:
        return self.records.get(self.key(output))

    def set(self, job_input: str, output: Path, status: str, fields: dict | None = None) -> dict:
        """Record ``status`` for ``output`` with ``error``, ``seconds``, ``frames`` and
        ``node`` from ``fields`` (other keys are ignored)."""
        rec = dict.fromkeys(self.FIELDS)
        rec.update({k: v for k, v in (fields or {}).items() if k in self.FIELDS[3:]})
        rec.update(input=str(job_input), output=self.key(output), status=status)
        if self.records.get(rec["output"]) != rec:
            self.records[rec["output"]] = rec
            self._dirty = True
        return rec

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if not self._dirty or (not force and now - self._written < self.interval_s):
            return
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in self.records.values()))
        self._written, self._dirty = now, False


def plan(jobs: list[Job], ledger: Ledger, stage: str, *, retry_failed: bool = False,
         overwrite: bool = False) -> tuple[list[Job], int]:
    """Which jobs to run, with every job's record set in ``ledger``: a complete output is
    ``done`` and skipped (unless ``overwrite``), a job that failed before stays ``failed``
    and skipped (unless ``retry_failed``), the others are ``pending``. Returns the jobs to
    run and the number skipped as complete."""
    run, complete = [], 0
    for job in jobs:
        old = ledger.get(job.output) or {}
        if not overwrite and is_complete(job.output, stage):
            kept = old if old.get("status") == "done" else record_of_complete(job.output, stage)
            ledger.set(job.input, job.output, "done", {k: kept.get(k) for k in ("seconds", "frames", "node")})
            complete += 1
        elif old.get("status") == "failed" and not retry_failed and not overwrite:
            ledger.set(job.input, job.output, "failed", old)
        else:
            ledger.set(job.input, job.output, "pending")
            run.append(job)
    return run, complete
