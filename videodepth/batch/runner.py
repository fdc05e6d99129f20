"""The Ray side of a batch: one task per job on a local or a running cluster, a bounded
queue of submissions, retries of dead workers, cancellation, the ledger and the progress bar.

Ray is an optional dependency (``pip install 'wildpose[batch]'``); only this module
imports it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from wildpose.errors import InputError, MissingPackageError
from wildpose.runtime import progress_bar

from .config import BatchConfig
from .jobs import Job, Ledger, remove_partial_folders
from .task import execute

log = logging.getLogger(__name__)

__all__ = ["BatchResult", "import_ray", "connect", "run_jobs"]


@dataclass
class BatchResult:
    """What a call of :func:`run_jobs` did: each job's outcome by output folder (``status``,
    ``error``, ``seconds``, ``frames``, ``node``, and ``task_s`` / ``pid`` where the worker
    reported them), the wall time from the first submission to the last result, and the
    clock time (``time.time()``) of the first submission."""

    outcomes: dict[str, dict] = field(default_factory=dict)
    wall_s: float = 0.0
    started: float = 0.0
    interrupted: bool = False


def import_ray():
    try:
        import ray
    except ImportError:
        raise MissingPackageError("wp-batch runs on Ray, which is not installed: "
                                  "pip install 'wildpose[batch]'") from None
    return ray


@contextmanager
def connect(address: str | None) -> Iterator[float]:
    """Start a local cluster (``address`` None) or join one; yields the seconds that took.
    A cluster already connected in this process (``ray.init`` by the caller) is used as it
    is and left running."""
    ray = import_ray()
    t = time.perf_counter()
    if ray.is_initialized():
        yield 0.0
        return
    try:
        # "local": a new cluster even where `ray start` runs one (plain ray.init() would join it).
        ray.init(address=address or "local", include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING, configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError) as e:
        where = "a local cluster" if address is None else f"the cluster at {address}"
        raise InputError(f"could not start or join {where}: {' '.join(str(e).split())}") from None
    try:
        yield time.perf_counter() - t
    finally:
        ray.shutdown()


def _slots(ray, cfg: BatchConfig) -> int:
    """How many jobs the cluster can run at once with the resources each asks for."""
    res = ray.cluster_resources()
    n = math.floor(res.get("CPU", 0) / cfg.cpus_per_task + 1e-9)
    if cfg.gpus_per_task:
        n = min(n, math.floor(res.get("GPU", 0) / cfg.gpus_per_task + 1e-9))
    if n == 0:
        raise InputError(f"the cluster has {res.get('CPU', 0):g} CPUs and {res.get('GPU', 0):g} GPUs: "
                         f"not enough for one job of {cfg.cpus_per_task:g} CPUs and "
                         f"{cfg.gpus_per_task:g} GPUs (--cpus-per-task, --gpus-per-task)")
    return n


def _lost(exc, cfg: BatchConfig, prog: str) -> dict:
    last = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    reason = last[-1].strip() if last else type(exc).__name__
    return {"status": "failed", "error": f"{prog}: error: the job ended without a result after "
            f"{cfg.retries + 1} attempt(s) ({type(exc).__name__}: {reason})"}


def run_jobs(jobs: list[Job], ledger: Ledger, cfg: BatchConfig, *, prog: str = "wp-depth",
             progress: bool = True, done_before: int = 0) -> BatchResult:
    """Run ``jobs`` on the connected cluster (:func:`connect`), one task each, recording each
    outcome in ``ledger`` as it arrives.

    ``prog`` names the command in the jobs' error lines. ``done_before`` counts videos of
    the batch that were complete already (shown on the progress bar).

    On an interruption (Ctrl-C, SIGTERM) no further job is submitted, the running ones are
    cancelled (their temporary folders removed; a job that finished meanwhile is recorded),
    the ledger is written and the interruption is raised again.
    """
    ray = import_ray()
    remote = ray.remote(execute).options(num_cpus=cfg.cpus_per_task, num_gpus=cfg.gpus_per_task,
                                         max_retries=cfg.retries, retry_exceptions=False)
    slots = _slots(ray, cfg)
    queue = list(reversed(jobs))
    inflight: dict = {}
    result = BatchResult()
    counts = {"done": done_before, "failed": 0}
    frames = 0
    bar = progress_bar(progress, len(jobs) + done_before, "videos", unit="video")
    bar.update(done_before)
    t0, result.started = time.perf_counter(), time.time()

    def record(job: Job, outcome: dict) -> None:
        nonlocal frames
        result.outcomes[ledger.key(job.output)] = outcome
        ledger.set(job.input, job.output, outcome["status"], outcome)
        if outcome["status"] in counts:
            counts[outcome["status"]] += 1
            bar.update(1)
        frames += outcome.get("frames") or 0
        if outcome["status"] != "done":
            remove_partial_folders(job.output)

    def collect(timeout: float) -> int:
        ready, _ = ray.wait(list(inflight), num_returns=len(inflight), timeout=timeout)
        for ref in ready:
            job = inflight.pop(ref)
            try:
                outcome = ray.get(ref)
            except ray.exceptions.TaskCancelledError:
                outcome = {"status": "pending"}
            except ray.exceptions.RayError as e:
                outcome = _lost(e, cfg, prog)
            record(job, outcome)
        return len(ready)

    shown = False
    try:
        while queue or inflight:
            while queue and len(inflight) < slots * cfg.queue_per_slot:
                job = queue.pop()
                inflight[remote.remote(job, cfg.threads, prog)] = job
            if collect(cfg.poll_s) or not shown:
                elapsed = time.perf_counter() - t0
                bar.set_postfix(done=counts["done"], failed=counts["failed"], running=min(len(inflight), slots),
                                fps=f"{frames / max(elapsed, 1e-9):.1f}")
                shown = True
            ledger.flush()
    except BaseException:  # Ctrl-C, SIGTERM: stop cleanly, then let the command report it
        result.interrupted = True
        _cancel(ray, inflight, cfg, collect, record)
        raise
    finally:
        result.wall_s = time.perf_counter() - t0
        bar.close()
        ledger.flush(force=True)
    return result


def _cancel(ray, inflight: dict, cfg: BatchConfig, collect, record) -> None:
    """Cancel the submitted jobs: each running one gets an interruption (its output folder
    code removes its temporary folder); what still runs after the grace time is killed and
    its temporary folders removed here. Jobs not run stay ``pending``."""
    for ref in inflight:
        ray.cancel(ref)
    deadline = time.monotonic() + cfg.cancel_grace_s
    try:
        while inflight and time.monotonic() < deadline:
            collect(min(cfg.poll_s, max(0.0, deadline - time.monotonic())))
    except BaseException:  # a second Ctrl-C: kill at once
        pass
    for ref in inflight:
        ray.cancel(ref, force=True)
    ray.wait(list(inflight), num_returns=len(inflight), timeout=cfg.cancel_grace_s)  # the kills land
    for job in inflight.values():
        record(job, {"status": "pending"})
    inflight.clear()
