"""Output folders written atomically: built under a temporary name and moved into place
only when complete, so a crash or an error leaves no half-written result and loses nothing
that was already there.

- :class:`OutputFolder` builds a whole folder beside its destination (the pose stage's).
- :class:`FolderUpdate` builds entries inside an existing folder and moves them in, replacing
  same-named ones (the depth stage's, which adds to a pose-stage folder).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterable
from pathlib import Path

from ..errors import OutputExistsError
from .atomic import UMASK

__all__ = ["OutputFolder", "FolderUpdate", "swap_folder"]


def swap_folder(src: Path, dst: Path) -> None:
    """Rename folder ``src`` onto the existing ``dst``. The old ``dst`` is moved aside first
    (renaming onto a non-empty folder is not possible) and deleted once ``src`` is in place;
    if that rename fails, the old one is put back."""
    old = dst.with_name(f".{dst.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    os.rename(dst, old)
    try:
        os.rename(src, dst)
    except BaseException:
        os.rename(old, dst)
        raise
    shutil.rmtree(old, ignore_errors=True)


class OutputFolder:
    """Context manager that builds an output folder atomically.

    ``with OutputFolder(path) as tmp:`` yields a fresh temporary folder beside ``path``
    (``.{name}.partial-{pid}-*``) to write into. On success it is renamed to ``path``; on an
    exception it is deleted and any previous ``path`` is left untouched. Temporary folders
    that a killed run left behind (their process is gone) are removed on the next entry.

    An existing ``path`` raises OutputExistsError on entry unless ``overwrite``; with
    ``overwrite`` the old folder is replaced only once the new one is complete, and only if
    it is empty or holds ``marker`` (the file every output of its kind has), so that a
    mistyped ``--out`` cannot wipe an unrelated folder. A ``path`` that is, or holds, one
    of ``inputs`` is always refused.
    """

    def __init__(self, path: str | Path, overwrite: bool = False, *, marker: str | None = None,
                 inputs: Iterable[str | Path] = ()):
        self.path = Path(os.path.abspath(path))  # "." and "dir/.." have no name to build on
        self.overwrite = overwrite
        self.marker = marker
        self.inputs = [Path(p) for p in inputs if p is not None]
        self._tmp: Path | None = None

    def check(self) -> None:
        """Raise OutputExistsError now if entering would: call it before long work."""
        if not self.path.exists():
            return
        if not self.path.is_dir():
            raise OutputExistsError(f"output {self.path} exists and is not a folder")
        target = self.path.resolve()
        for src in self.inputs:
            if src.exists() and (src.resolve() == target or target in src.resolve().parents):
                raise OutputExistsError(f"output folder {self.path} holds the input {src}; "
                                        "choose an output folder outside the input")
        if not self.overwrite:
            raise OutputExistsError(f"output folder {self.path} exists; choose another path "
                                    "or replace it with --overwrite")
        if self.marker and not (self.path / self.marker).exists() and any(self.path.iterdir()):
            raise OutputExistsError(f"output folder {self.path} is not empty and holds no "
                                    f"{self.marker}, so it is not an earlier output; it is "
                                    "left alone: choose another path or remove it yourself")

    def __enter__(self) -> Path:
        self.check()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._remove_abandoned()
        self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-{os.getpid()}-",
                                          dir=self.path.parent))
        os.chmod(self._tmp, 0o777 & ~UMASK)  # mkdtemp creates 0700; give the usual permissions
        return self._tmp

    def __exit__(self, exc_type, exc, tb) -> bool:
        tmp, self._tmp = self._tmp, None
        if exc_type is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        if not self.path.exists():
            os.rename(tmp, self.path)
            return False
        try:
            swap_folder(tmp, self.path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return False

    def _remove_abandoned(self) -> None:
        """Delete this path's temporary siblings whose process no longer runs (SIGKILL), and
        the temporaries of an output folder built inside one of them (``..{name}.partial-*``:
        the pose stage's, of a killed wp-depth)."""
        _remove_dead_temporaries(self.path.parent, rf"\.\.?{re.escape(self.path.name)}\.(?:partial|old)-")


def _remove_dead_temporaries(folder: Path, prefix: str) -> None:
    """Delete the folders in ``folder`` named ``<prefix><pid>-<suffix>`` (``prefix`` a regular
    expression) whose process no longer runs: what a killed run left behind."""
    pattern = re.compile(rf"^{prefix}(\d+)-[\w.-]+$")
    for entry in folder.iterdir():
        m = pattern.match(entry.name)
        if m and entry.is_dir() and not _process_alive(int(m.group(1))):
            shutil.rmtree(entry, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class FolderUpdate:
    """Context manager that adds entries to an existing folder atomically.

    ``with FolderUpdate(folder, owned) as tmp:`` yields a fresh temporary folder inside
    ``folder`` to write into. On success every entry of it replaces the same-named entry of
    ``folder``, and the names in ``owned`` that this run did not write are removed, so the
    folder holds one run's results only. The temporary folder (``<prefix><pid>-*``) is always
    deleted; on an exception ``folder`` is left untouched. Temporary folders that a killed
    run left behind (their process is gone) are removed on the next entry.
    """

    def __init__(self, folder: str | Path, owned: Iterable[str] = (), *, prefix: str = ".update-partial-"):
        self.folder = Path(folder)
        self.owned = tuple(owned)
        self.prefix = prefix
        self._tmp: Path | None = None

    def __enter__(self) -> Path:
        _remove_dead_temporaries(self.folder, re.escape(self.prefix))
        self._tmp = Path(tempfile.mkdtemp(prefix=f"{self.prefix}{os.getpid()}-", dir=self.folder))
        return self._tmp

    def __exit__(self, exc_type, exc, tb) -> bool:
        tmp, self._tmp = self._tmp, None
        try:
            if exc_type is None:
                self._move_in(tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return False

    def _move_in(self, tmp: Path) -> None:
        written = {entry.name for entry in tmp.iterdir()}
        for entry in sorted(tmp.iterdir()):
            dst = self.folder / entry.name
            if dst.is_dir():
                swap_folder(entry, dst)
            else:
                os.replace(entry, dst)
        for name in self.owned:
            stale = self.folder / name
            if name not in written and (stale.exists() or stale.is_symlink()):
                shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
