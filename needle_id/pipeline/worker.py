"""Set-up of the Dask workers that run stage tasks: threads, malloc, imports.

Measured on this machine (``docs/scaling.md``): with distributed's default nanny
environment, stage code took 20-40 % more CPU in a worker than in a plain
process, all of it in page faults caused by ``MALLOC_TRIM_THRESHOLD_``; with the
settings here, a worker runs the same stage within a few per cent of a plain
process.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["WORKER_ENV", "QUIET_RUNTIME", "WorkerSetup", "worker_setup", "runtime_settings",
           "STAGE_MODULES", "import_stage_code", "forkserver_preload", "forkserver_release"]

#: Environment of the local cluster's worker processes (set before they start): one
#: thread for the BLAS libraries and numba, as distributed's default, but not its
#: ``MALLOC_TRIM_THRESHOLD_=65536``.  Setting that variable switches off glibc's
#: dynamic mmap threshold, so every array above 128 kB is a fresh ``mmap`` whose pages
#: fault in one by one: measured here, 93,000-194,000 minor faults and +20-40 % CPU per
#: stage (tracking, relaxation) against under 4,000 faults in a plain process.
WORKER_ENV: dict[str, str] = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                              "NUMBA_NUM_THREADS": "1", "NEEDLE_ID_LOCAL_WORKER": "1"}

#: Dask configuration of our own LocalCluster (scheduler, nannies and workers take it when they
#: start): its background work slowed to what seconds-long stage tasks need.  Measured here
#: (a 15 s busy task on a 1-worker cluster, loaded machine): distributed's defaults cost 4.2 %
#: of a core beside the task (client process 2.1 s, worker 2.0 s per 100 s), these 1.0 %.
#: The statistical profiler (a stack sample every 10 ms) feeds only the dashboard's profile
#: page; the event-loop tick, system and memory monitors poll 25, 4 and 10 times less often
#: (the memory limits still act within a second).
QUIET_RUNTIME: dict[str, object] = {"distributed.worker.profile.enabled": False,
                                    "distributed.admin.tick.interval": "500ms",
                                    "distributed.admin.system-monitor.interval": "2s",
                                    "distributed.worker.memory.monitor-interval": "1s"}

#: Set in the worker processes of our own LocalCluster (``WORKER_ENV``): they may skip the
#: interpreter's teardown when they close (see :func:`_exit_fast`).
LOCAL_WORKER_MARK = "NEEDLE_ID_LOCAL_WORKER"
_CLOSING = False

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3     # glibc mallopt parameters (malloc.h)
_SETUP_DONE: dict[str, Any] | None = None


def _on_worker() -> bool:
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return False
    return True


def worker_setup(on_worker: bool | None = None) -> dict[str, Any]:
    """Make this Dask worker process run stage code as fast as a plain process (idempotent).

    * OpenCV gets one thread (one task at a time per core; distributed already
      limits OMP/MKL/OpenBLAS).
    * When ``MALLOC_TRIM_THRESHOLD_`` is set (a nanny with distributed's default
      environment, e.g. ``dask worker`` of an existing cluster), glibc's mmap and
      trim thresholds are raised to the values its dynamic threshold reaches in a
      plain process (32 MiB, 64 MiB), so large temporary arrays reuse heap memory
      instead of page-faulting fresh ``mmap`` pages.

    Parameters
    ----------
    on_worker : bool, optional
        Whether this process is a Dask worker (default: ask distributed, which
        knows only inside a task).

    Returns what was done (for tests and logs).  Outside a worker it does nothing.
    """
    global _SETUP_DONE
    if _SETUP_DONE is not None:
        return _SETUP_DONE
    if not (_on_worker() if on_worker is None else on_worker):
        return {"on_worker": False}
    done: dict[str, Any] = {"on_worker": True, "malloc_adjusted": False}
    try:
        import cv2

        cv2.setNumThreads(1)
        done["cv2_threads"] = cv2.getNumThreads()
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass
    if "MALLOC_TRIM_THRESHOLD_" in os.environ and sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6")
            done["malloc_adjusted"] = bool(libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)) and \
                bool(libc.mallopt(_M_TRIM_THRESHOLD, 64 << 20))
        except (OSError, AttributeError):        # not glibc: leave malloc alone
            pass
    _SETUP_DONE = done
    return done


class WorkerSetup(WorkerPlugin):
    """Dask worker plugin running :func:`worker_setup` on every (also restarted) worker."""

    name = "needle-id-worker-setup"

    def setup(self, worker: Any) -> None:
        """Called by distributed when the plugin is registered or a worker starts."""
        worker_setup(on_worker=True)
        if os.environ.get(LOCAL_WORKER_MARK) == "1":
            import atexit

            atexit.register(_exit_fast)

    def teardown(self, worker: Any) -> None:
        """The worker closes: a worker of our own LocalCluster may then exit without teardown."""
        global _CLOSING
        from distributed.core import Status

        # (also called when the plugin is only replaced: then the worker is not closing)
        if getattr(worker, "status", None) in (Status.closing, Status.closing_gracefully, Status.closed):
            _CLOSING = True


def _exit_fast() -> None:
    """Last ``atexit`` step of a local worker that closed normally: ``os._exit(0)``.

    A closing worker holds nothing of value (every stage is committed to disk by its
    task; results went to the client), yet the interpreter's teardown of a worker
    that ran stages (freeing its heap, numba and LLVM, hundreds of modules) kept its
    nanny waiting: measured here 2.4-3.9 s under load after the last ``atexit``
    handler, hitting the nanny's 4 s kill timeout; a fixed cost at the end of every
    batch.  Logs and standard streams are flushed first.  A worker that dies or
    exits any other way is left alone.
    """
    if not _CLOSING:
        return
    import logging

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os._exit(0)


def runtime_settings() -> dict[str, Any]:
    """What sets the speed of stage code in this process: thread counts, malloc, GC, niceness.

    For ``benchmarks/bench_batch.py``: a plain loop and a Dask worker compare fairly only
    when these agree (printed side by side).  Reads settings, changes nothing.
    """
    import gc
    import threading

    out: dict[str, Any] = {k: os.environ.get(k) for k in (*WORKER_ENV, "MALLOC_TRIM_THRESHOLD_",
                                                           "MALLOC_ARENA_MAX", "PYTHONMALLOC")}
    out["gc_threshold"] = list(gc.get_threshold())
    out["gc_enabled"] = gc.isenabled()
    out["nice"] = os.nice(0)
    out["main_thread"] = threading.current_thread() is threading.main_thread()
    try:
        out["cpus_allowed"] = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        out["cpus_allowed"] = None
    try:
        import cv2

        out["cv2_threads"] = cv2.getNumThreads()
    except ImportError:  # pragma: no cover
        out["cv2_threads"] = None
    try:
        import numba

        out["numba_threads"] = numba.config.NUMBA_NUM_THREADS
    except ImportError:  # pragma: no cover
        out["numba_threads"] = None
    out["switch_interval_s"] = sys.getswitchinterval()
    return out


#: The modules stage tasks run (what a worker's warm-up and the forkserver preload import).
#: ``needle_id.identify`` and ``needle_id.model`` import their names lazily, so the stage
#: code is named module by module.
STAGE_MODULES: tuple[str, ...] = (
    "needle_id.pipeline.stages", "needle_id.pipeline.validation_stage", "needle_id.reports.fit_report",
    "needle_id.identify.runners", "needle_id.identify.final_stage", "needle_id.identify.final_fit",
    "needle_id.tracking", "needle_id.tracking.calibration", "needle_id.model.simulator",
    "needle_id.model.sensitivity")


def import_stage_code() -> None:
    """Import :data:`STAGE_MODULES` (once per process)."""
    import importlib

    for m in STAGE_MODULES:
        importlib.import_module(m)


def _warm_up() -> float:
    """Import the code the stages run (seconds taken); a task sent to each new worker.

    In a worker forked from the local cluster's forkserver (see
    :func:`forkserver_preload`) the modules are imported already and this takes
    milliseconds.
    """
    t = time.perf_counter()
    worker_setup()
    import_stage_code()
    return time.perf_counter() - t


#: Module the local cluster's forkserver imports before it forks any worker.
PRELOAD_MODULE = "needle_id.pipeline.worker_preload"


def forkserver_preload() -> None:
    """Make the local cluster's workers forks of one process that imported the stage code.

    With distributed's default ``spawn``, every worker process imports numpy, scipy,
    pandas, numba, lmfit, OpenCV, distributed and needle-id itself (~2.6 s of CPU
    each, measured here), and two workers starting at once on two cores compete with
    each other and with the client for the cores before the first stage.  With the
    ``forkserver`` method, one server process imports all of it once
    (:mod:`needle_id.pipeline.worker_preload`) and each worker is a fork of it that
    shares those pages.  The server is started with the environment of the first
    worker (the nanny puts ``WORKER_ENV`` into the environment before it starts a
    worker), so BLAS and numba are on one thread there too.

    Call inside the ``dask.config`` block that sets
    ``distributed.worker.multiprocessing-method`` to ``forkserver`` (it exists on
    Linux and macOS, not on Windows), and :func:`forkserver_release` when the cluster
    is closed.  A forkserver already running in this process keeps what it imported.
    """
    global _FORKSERVER_USERS
    from distributed.utils import get_mp_context

    ctx = get_mp_context()   # (the first call sets distributed's own preload list)
    ctx.set_forkserver_preload(["distributed", PRELOAD_MODULE])
    with _FORKSERVER_LOCK:
        _FORKSERVER_USERS += 1


def forkserver_release() -> None:
    """A cluster of :func:`forkserver_preload` closed: the last one stops the forkserver.

    The server would otherwise outlive the cluster (holding its memory) and, once this
    process exits, be reparented without anyone waiting for it, so the CPU time of the
    workers it forked would be missing from this process's children (``RUSAGE_CHILDREN``,
    what ``benchmarks/bench_batch.py`` counts).  Its workers have exited (and been reaped
    by it) when their cluster has closed.
    """
    global _FORKSERVER_USERS
    with _FORKSERVER_LOCK:
        _FORKSERVER_USERS = max(0, _FORKSERVER_USERS - 1)
        if _FORKSERVER_USERS:
            return
        from multiprocessing import forkserver

        stop = getattr(getattr(forkserver, "_forkserver", None), "_stop", None)
        if stop is not None:
            try:
                stop()
            except OSError:      # already gone
                pass


_FORKSERVER_USERS = 0
_FORKSERVER_LOCK = threading.Lock()
