"""The end of a batch as the user sees it: one line of totals and a table of the failures."""

from __future__ import annotations

import sys
from pathlib import Path

from .jobs import Job, Ledger
from .runner import BatchResult

__all__ = ["print_summary", "table"]


def table(header: list[str], rows: list[list[str]]) -> str:
    """Rows under a header, columns padded to their widest cell."""
    width = [max(len(str(r[c])) for r in [header, *rows]) for c in range(len(header))]
    line = lambda r: "  ".join(str(v).ljust(w) for v, w in zip(r, width)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in width]), *map(line, rows)])


def print_summary(ledger: Ledger, jobs: list[Job], result: BatchResult | None, out: Path,
                  file=None) -> int:
    """Print the batch's totals and failures (on ``file``, default stderr); return the exit
    code (0 all done, 1 some failed or were not run)."""
    file = file or sys.stderr
    recs = [(job, ledger.get(job.output)) for job in jobs]
    status = [r["status"] for _, r in recs]
    ran = result.outcomes if result else {}
    done_now = [r for k, r in ran.items() if r["status"] == "done"]
    frames = sum(r.get("frames") or 0 for r in done_now)
    wall = result.wall_s if result else 0.0
    print(f"wp-batch: {status.count('done')} done ({len(done_now)} run now, "
          f"{status.count('done') - len(done_now)} complete before), {status.count('failed')} failed, "
          f"{status.count('pending')} pending; {frames} frames in {wall:.1f} s "
          f"({frames / max(wall, 1e-9):.1f} frames/s) -> {out}", file=file)
    failed = [[job.name, r.get("error") or ""] for job, r in recs if r["status"] == "failed"]
    if failed:
        print(table(["video", "error"], failed), file=file)
    return 0 if status.count("done") == len(jobs) else 1
