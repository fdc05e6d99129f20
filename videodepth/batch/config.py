"""Settings of a batch run (importable without Ray or torch, for wp-batch --help)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BatchConfig"]


@dataclass
class BatchConfig:
    """Settings of :func:`run_jobs`.

    Attributes:
        address: None to start a local cluster with this machine's cores, ``"auto"`` to
            join the cluster started on this machine (``ray start --head``), or
            ``HOST:PORT`` of a cluster's head.
        cpus_per_task: CPUs Ray reserves for each job; the job's thread pools get as many
            (at least one).
        gpus_per_task: GPUs (a fraction shares one) Ray reserves for each job; with any,
            the job runs its depth optimiser on ``cuda`` unless its options name a device.
        retries: times Ray reruns a job whose worker process died (killed, out of memory,
            node lost). A job that fails by itself (bad input) is not rerun.
        queue_per_slot: jobs submitted ahead per free slot of the cluster; it keeps the
            driver's queue short for large batches and lets Ctrl-C stop the submissions.
        cancel_grace_s: on interruption, seconds the cancelled jobs get to remove their
            temporary folders before their workers are killed.
        poll_s: seconds between checks for finished jobs (and progress updates).
    """

    address: str | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    retries: int = 2
    queue_per_slot: int = 2
    cancel_grace_s: float = 10.0
    poll_s: float = 0.5

    @property
    def threads(self) -> int:
        return max(1, int(self.cpus_per_task))
