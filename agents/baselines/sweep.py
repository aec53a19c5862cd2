"""Run many independent jobs (algorithms × tasks × seeds) in parallel: local processes or Ray.

The local backend is ``concurrent.futures.ProcessPoolExecutor`` with the ``spawn`` start method
(every job in a fresh interpreter, one torch thread each); ``backend="ray"`` hands the same jobs
to Ray (``pip install ray``, an optional extra): ``ray_address=None`` starts a local Ray
instance, ``"auto"`` or ``"ray://host:10001"`` connects to an existing cluster. No scheduler of
our own: each job is one function call, results come back in job order. A job's result depends
only on its arguments (the seed is part of them), not on the backend or the worker count.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

__all__ = ["BACKENDS", "JobOutcome", "run_sweep", "ray_available"]

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class JobOutcome:
    """One job's outcome: ``result`` if it returned, else ``error`` (the traceback text)."""

    job: Any
    result: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        """Whether the job returned."""
        return self.error is None


def ray_available() -> bool:
    """Whether ``import ray`` works."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def _guarded(fn: Callable[[Any], Any], job: Any) -> JobOutcome:
    try:
        return JobOutcome(job, fn(job))
    except Exception:
        return JobOutcome(job, error=traceback.format_exc())


def run_sweep(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    backend: str = "local",
    workers: int | None = None,
    ray_address: str | None = None,
) -> list[JobOutcome]:
    """Call ``fn(job)`` for every job in parallel; outcomes in job order (errors captured).

    Args:
        fn: A module-level (picklable) function of one job.
        jobs: Picklable job descriptions.
        backend: ``"local"`` (spawned processes) or ``"ray"``.
        workers: Parallel jobs; default ``min(len(jobs), os.cpu_count())``. ``workers=1`` with
            the local backend runs in this process (no spawn).
        ray_address: Ray cluster to connect to; ``None`` starts a local instance.

    Raises:
        ValueError: Unknown backend or ``workers < 1``.
        ImportError: ``backend="ray"`` without Ray installed (with the pip hint).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    jobs = list(jobs)
    if not jobs:
        return []
    n = min(len(jobs), os.cpu_count() or 1) if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if backend == "ray":
        return _run_ray(fn, jobs, n, ray_address)
    if n == 1:
        return [_guarded(fn, job) for job in jobs]
    with ProcessPoolExecutor(
        max_workers=n, mp_context=get_context("spawn"), initializer=_init_worker
    ) as pool:
        futures = [pool.submit(_guarded, fn, job) for job in jobs]
        return [f.result() for f in futures]


def _run_ray(
    fn: Callable[[Any], Any], jobs: list[Any], workers: int, address: str | None
) -> list[JobOutcome]:
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            "backend='ray' needs Ray: pip install 'brachiation-ilqgld[ray]' (or pip install ray)"
        ) from e
    started = False
    if not ray.is_initialized():
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_ray_job)
        refs = [remote.remote(fn, job) for job in jobs]
        return list(ray.get(refs))
    finally:
        if started:
            ray.shutdown()


def _ray_job(fn: Callable[[Any], Any], job: Any) -> JobOutcome:
    _init_worker()
    return _guarded(fn, job)
