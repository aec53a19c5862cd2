"""The one job runner: independent jobs onto local processes or a Ray cluster.

Every sweep of the package (``reproduce``'s experiments, the baselines' runs, ``robustness``'s
controller × plant runs) is a list of independent jobs whose results depend only on their
arguments (the seed is one of them). :func:`run_jobs` maps a module-level function over them
and knows nothing of what it computes:

* ``backend="local"`` (default): a ``ProcessPoolExecutor`` of ``spawn``-ed interpreters (one
  BLAS/torch thread each); ``workers=1`` runs the jobs in this process, one after the other.
* ``backend="ray"``: the same jobs as Ray tasks (``pip install 'brachiation-ilqgld[ray]'``);
  ``ray_address=None`` starts a local Ray instance of ``workers`` CPUs (its workers import
  from this process's ``sys.path``, as spawned workers do), ``"auto"`` or ``"host:6379"`` /
  ``"ray://host:10001"`` joins an existing cluster (whose workers must import the package
  and the job's function: install it there).

Outcomes come back in job order whatever the backend, the worker count or the order in which
jobs finish; ``on_done(i, outcome)`` is called in this process as each job finishes (progress
bars, resumable records). A job's exception is captured in its :class:`JobOutcome` (with the
traceback text) rather than stopping the others. Ctrl-C cancels the queued jobs and stops the
workers before re-raising; on Linux a local worker also dies when its main process is killed.
"""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

from agents.control.multistart import stop_pool

__all__ = [
    "BACKENDS",
    "JobOutcome",
    "ClusterError",
    "run_jobs",
    "ray_available",
    "check_backend",
    "probe_cluster",
    "raise_os_error",
]

#: Backends of :func:`run_jobs`.
BACKENDS: tuple[str, ...] = ("local", "ray")

RAY_HINT = "backend 'ray' needs Ray: pip install 'brachiation-ilqgld[ray]' (or pip install ray)"


class ClusterError(RuntimeError):
    """The Ray cluster of ``--ray-address`` could not be joined (nothing ran on it)."""


@dataclass(frozen=True)
class JobOutcome:
    """One job's outcome: ``result`` if it returned, else ``error`` (the traceback text)."""

    job: Any
    result: Any = None
    error: str | None = None
    os_error: tuple[int, str, str | None] | None = None  # (errno, strerror, filename) of an OSError

    @property
    def ok(self) -> bool:
        """Whether the job returned."""
        return self.error is None


def raise_os_error(outcomes: Sequence[JobOutcome]) -> None:
    """Re-raise the first job's ``OSError`` here (a full disk in a worker is the caller's fault too).

    Lets the command report it as one line, as it does an ``OSError`` of its own process.
    """
    for o in outcomes:
        if o.os_error is not None:
            code, msg, filename = o.os_error
            raise OSError(code, msg, filename)


def ray_available() -> bool:
    """Whether ``import ray`` works."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def check_backend(backend: str, ray_address: str | None = None) -> None:
    """Refuse an unknown backend, Ray without the extra, or an address without Ray.

    Raises:
        ValueError: Naming the value and what is allowed (the CLI's one-line error).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray" and not ray_available():
        raise ValueError(RAY_HINT)
    if ray_address is not None and backend != "ray":
        raise ValueError(f"--ray-address {ray_address!r} needs --backend ray (got {backend!r})")
    if ray_address is not None:
        _check_address(ray_address)


def probe_cluster(address: str, timeout_s: float = 5.0) -> None:
    """:class:`ClusterError` unless ``HOST:PORT`` accepts a TCP connection within ``timeout_s``.

    Ray itself retries an unreachable address for minutes; ``auto`` is left to Ray.
    """
    import socket

    if address == "auto":
        return
    host, _, port = _host_port(address)
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as err:
        raise ClusterError(
            f"cannot join the Ray cluster at {address!r}: no answer on {host}:{port} ({err})"
        ) from None


def _host_port(address: str) -> tuple[str, str, str]:
    """``(host, ":", port)`` of ``HOST:PORT`` or ``ray://HOST:PORT`` (``sep`` empty if none)."""
    rest = address[len("ray://") :] if address.startswith("ray://") else address
    return rest.rpartition(":")


def _check_address(address: str) -> None:
    """``auto``, ``HOST:PORT`` or ``ray://HOST:PORT`` with a port in [1, 65535] (Ray's forms)."""
    text = str(address)
    host, sep, port = _host_port(text)
    ok = text == "auto" or (
        bool(sep) and bool(host) and port.isdigit() and 1 <= int(port) <= 65535
        and not any(c.isspace() for c in host)
    )  # fmt: skip
    if not ok:
        raise ValueError(
            f"--ray-address must be 'auto', HOST:PORT or ray://HOST:PORT (port 1-65535), "
            f"got {address!r}"
        )


def _init_worker() -> None:
    """One thread per worker for BLAS and torch; the worker dies with its parent.

    On Linux the worker asks the kernel for SIGTERM when the process that started it dies
    (``prctl(PR_SET_PDEATHSIG)``), so no worker outlives a main process killed with SIGKILL.
    """
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    _die_with_parent()


def _die_with_parent() -> None:
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # best effort: no prctl here
        return
    if os.getppid() == 1:  # the parent died before the call: follow it now
        os._exit(1)


def _guarded(fn: Callable[[Any], Any], job: Any) -> JobOutcome:
    try:
        return JobOutcome(job, fn(job))
    except OSError as e:
        info = (int(e.errno or 0), str(e.strerror), None if e.filename is None else str(e.filename))
        return JobOutcome(job, error=traceback.format_exc(), os_error=info if e.errno else None)
    except Exception:
        return JobOutcome(job, error=traceback.format_exc())


def _resolve_workers(workers: int | None, n_jobs: int) -> int:
    n = min(n_jobs, os.cpu_count() or 1) if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    return n


def run_jobs(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    backend: str = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    on_done: Callable[[int, JobOutcome], None] | None = None,
) -> list[JobOutcome]:
    """``fn(job)`` for every job in parallel; outcomes in job order (errors captured).

    Args:
        fn: A module-level (picklable) function of one job.
        jobs: Picklable job descriptions.
        backend: ``"local"`` (spawned processes) or ``"ray"``.
        workers: Parallel jobs; default ``min(len(jobs), os.cpu_count())``. ``workers=1`` with
            the local backend runs in this process (no spawn).
        ray_address: Ray cluster to connect to; ``None`` starts a local instance.
        on_done: Called with ``(job index, outcome)`` as each job finishes.

    Raises:
        ValueError: Unknown backend or ``workers < 1``.
        ImportError: ``backend="ray"`` without Ray installed (with the pip hint).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    jobs = list(jobs)
    n = _resolve_workers(workers, max(1, len(jobs)))
    if not jobs:
        return []
    if backend == "ray":
        return _run_ray(fn, jobs, n, ray_address, on_done)
    if n == 1:
        out = []
        for i, job in enumerate(jobs):
            out.append(_guarded(fn, job))
            if on_done is not None:
                on_done(i, out[-1])
        return out
    return _run_local(fn, jobs, n, on_done)


#: The one warning of the resource tracker silenced (see :func:`_quiet_resource_tracker`).
_TRACKER_WARNING = "ignore:resource_tracker:UserWarning"


def _quiet_resource_tracker() -> None:
    """Silence the resource tracker's "leaked semaphore objects" warning, only that one.

    Workers stopped on Ctrl-C or SIGTERM cannot release the semaphores they made (their own
    pools, torch); the tracker that the spawned processes share removes them when the run
    ends, which is what should happen, and warns about it below the CLI's one line. The
    tracker is a process of its own started at the first pool, so it reads the filter from
    ``PYTHONWARNINGS``.
    """
    current = os.environ.get("PYTHONWARNINGS", "")
    if _TRACKER_WARNING not in current:
        os.environ["PYTHONWARNINGS"] = ",".join(filter(None, (current, _TRACKER_WARNING)))


def _run_local(
    fn: Callable[[Any], Any],
    jobs: list[Any],
    workers: int,
    on_done: Callable[[int, JobOutcome], None] | None,
) -> list[JobOutcome]:
    _quiet_resource_tracker()
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=get_context("spawn"), initializer=_init_worker
    )
    try:
        futures = {pool.submit(_guarded, fn, job): i for i, job in enumerate(jobs)}
        results: list[JobOutcome | None] = [None] * len(jobs)
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in sorted(done, key=futures.__getitem__):
                i = futures[f]
                results[i] = f.result()
                if on_done is not None:
                    on_done(i, results[i])  # type: ignore[arg-type]
    except BaseException:
        # Ctrl-C (or a failing on_done): no queued job starts, no worker outlives the call
        stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return results  # type: ignore[return-value]


def _run_ray(
    fn: Callable[[Any], Any],
    jobs: list[Any],
    workers: int,
    address: str | None,
    on_done: Callable[[int, JobOutcome], None] | None,
) -> list[JobOutcome]:
    try:
        import ray
    except ImportError as e:
        raise ImportError(RAY_HINT) from e
    started = False
    if not ray.is_initialized():
        if address is None:
            # a local instance imports what this process imports (as spawned workers do)
            path = os.pathsep.join(p for p in sys.path if p)
            ray.init(
                num_cpus=workers, include_dashboard=False, log_to_driver=False,
                runtime_env={"env_vars": {"PYTHONPATH": path}},
            )  # fmt: skip
        else:
            probe_cluster(address)
            try:
                ray.init(address=address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError, TimeoutError) as err:
                raise ClusterError(f"cannot join the Ray cluster at {address!r}: {err}") from err
        started = True
    refs: list[Any] = []
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        refs = [remote.remote(fn, job) for job in jobs]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[JobOutcome | None] = [None] * len(jobs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                results[i] = ray.get(ref)
                if on_done is not None:
                    on_done(i, results[i])  # type: ignore[arg-type]
        return results  # type: ignore[return-value]
    except BaseException:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


def _ray_job(fn: Callable[[Any], Any], job: Any) -> JobOutcome:
    _init_worker()
    return _guarded(fn, job)
