"""Run stage graphs on Dask: a ``dask.distributed`` cluster, or Dask's synchronous scheduler.

One code path for ``needle-id fit`` and ``needle-id batch``: :func:`run_jobs` turns
one or more stage graphs (one per dataset) into a single Dask graph, stages as
tasks whose Dask keys are ``<stage name>-<content key>``, and runs it on an
:class:`Executor`:

* :class:`DaskExecutor` -- a ``dask.distributed`` ``Client`` on a ``LocalCluster``
  (one single-threaded worker process per core by default) or on an existing
  scheduler (``tcp://host:port``).  Workers read datasets and write stage
  folders on a path they share with the client; nothing is copied.
* :class:`SyncExecutor` -- Dask's own synchronous scheduler, in-process, one task
  after the other (``workers=1``, tests, debugging with pdb).

The client computes every stage's content key and looks up the stage cache
before submitting anything, so a rerun on cached stages starts no cluster.  A
stage task (:func:`~needle_id.pipeline.runner.execute_stage`) commits its folder
atomically and never raises: a failing stage becomes a ``"failed"`` outcome and
its dependents ``"skipped"``, independent stages still run.  A task lost with
its worker is retried by Dask on another worker; one that keeps killing its
workers is reported ``"failed"`` with the Dask error.
"""

from __future__ import annotations

import os
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .runner import (Stage, StageOutcome, _order, blocking_upstream, cached_outcome, execute_stage,
                     skipped_outcome, stage_key_of)

__all__ = ["Executor", "DaskExecutor", "SyncExecutor", "make_executor", "GraphJob", "JobResult",
           "run_jobs", "stage_kind", "stage_priorities", "finish_priority", "STAGE_COST_S",
           "default_workers"]

Progress = Callable[[str, str, str], None]


class Executor(ABC):
    """Where a Dask graph of stage tasks runs."""

    @abstractmethod
    def compute(self, tasks: Mapping[str, Any],
                on_done: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
        """Compute Dask ``delayed`` objects.

        Parameters
        ----------
        tasks : mapping of str to dask.delayed.Delayed
            Task key to delayed object (they may depend on each other).
        on_done : callable, optional
            ``on_done(key, value)`` as each task finishes; ``value`` is the
            exception for a task that failed inside Dask (e.g. a lost worker).

        Returns
        -------
        dict
            Task key to value (or exception).
        """

    @property
    def dashboard_link(self) -> str | None:
        """Address of the Dask dashboard, when one is running."""
        return None

    @property
    def parallelism(self) -> int:
        """How many tasks run at once (the group size of :func:`stage_priorities`)."""
        return 1

    @property
    def description(self) -> str:
        """One line saying where tasks run."""
        return type(self).__name__

    def close(self) -> None:
        """Release the cluster (if any)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SyncExecutor(Executor):
    """Dask's synchronous scheduler: every task in this process, one after the other."""

    def compute(self, tasks: Mapping[str, Any],
                on_done: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
        import dask
        from dask.callbacks import Callback

        wanted = set(tasks)

        class _Tick(Callback):
            def _posttask(self, key: Any, result: Any, dsk: Any, state: Any, worker_id: Any) -> None:
                if on_done is not None and key in wanted:
                    on_done(key, result)

        keys = list(tasks)
        with _Tick():
            values = dask.compute(*[tasks[k] for k in keys], scheduler="synchronous", optimize_graph=False)
        return dict(zip(keys, values))

    @property
    def description(self) -> str:
        return "Dask synchronous scheduler (in-process)"


class _Starter(threading.Thread):
    """Runs ``connect()`` in a thread; ``result`` is its value or exception after ``join()``."""

    def __init__(self, connect: Callable[[], Any]) -> None:
        super().__init__(name="needle-id-cluster-start", daemon=True)
        self._connect = connect
        self.result: Any = None
        self.start()

    def run(self) -> None:
        try:
            self.result = self._connect()
        except BaseException as exc:  # re-raised in the thread that uses the client
            self.result = exc


class DaskExecutor(Executor):
    """A ``dask.distributed`` client on a local cluster or an existing scheduler.

    Parameters
    ----------
    workers : int, optional
        Worker processes of the local cluster (default: one per core).
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:port``); then no local cluster.
    processes : bool
        Local workers as processes (default) or threads of this process.
    dashboard : bool
        Serve the Dask dashboard of the local cluster.
    host : str
        Interface of the local cluster (loopback by default).
    warm_up : bool
        Import the stage code in every worker as soon as it is up (a task per
        worker), so the first stage of each worker does not pay for it.
    forkserver : bool
        Local worker processes are forks of one server process that imported the
        stage code once (``multiprocessing`` forkserver,
        :func:`~needle_id.pipeline.worker.forkserver_preload`) instead of fresh
        interpreters that each import it (distributed's default ``spawn``).

    Every worker gets :class:`~needle_id.pipeline.worker.WorkerSetup` (OpenCV on one thread; glibc's malloc
    thresholds back to plain-process values when the worker's nanny set
    ``MALLOC_TRIM_THRESHOLD_``).  The cluster starts at the first :meth:`compute`, so a run that finds every
    stage cached starts none.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, *,
                 processes: bool = True, dashboard: bool = True, host: str = "127.0.0.1",
                 warm_up: bool = True, forkserver: bool = True) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.scheduler = scheduler
        self.processes = processes
        self.dashboard = dashboard
        self.host = host
        self.warm_up = warm_up
        self.forkserver = forkserver
        self._forked = False
        self._cluster: Any = None
        self._client: Any = None
        self._warm: list[Any] = []
        self._starting: _Starter | None = None

    def _connect(self) -> Any:
        import multiprocessing

        from distributed import Client, LocalCluster

        import dask

        from .worker import QUIET_RUNTIME, WORKER_ENV, WorkerSetup, _warm_up, forkserver_preload

        if self.scheduler is not None:
            client = Client(self.scheduler, timeout="30s")
        else:
            # The nanny's default environment sets MALLOC_TRIM_THRESHOLD_, which costs
            # stage code 20-40 % more CPU in page faults (docs/scaling.md): ours has only the
            # one-thread limits; and Dask's background work is slowed to what seconds-long
            # tasks need (QUIET_RUNTIME; scheduler, nannies and workers read it as they start).
            # Worker processes are forks of one server that imported the stage code once
            # (forkserver_preload), not N fresh interpreters importing it side by side.
            conf: dict[str, Any] = {"distributed.nanny.pre-spawn-environ": dict(WORKER_ENV), **QUIET_RUNTIME}
            fork = self.processes and self.forkserver and "forkserver" in multiprocessing.get_all_start_methods()
            if fork:
                conf["distributed.worker.multiprocessing-method"] = "forkserver"
            with dask.config.set(conf):
                if fork:
                    forkserver_preload()
                    self._forked = True
                # (thread workers talk to the scheduler in memory: no host to listen on)
                where = dict(host=self.host) if self.processes else {}
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                             processes=self.processes,
                                             dashboard_address=":8787" if self.dashboard else None, **where)
                client = Client(self._cluster)
            # all workers up before the first tasks, or they queue on the first one
            client.wait_for_workers(self.workers, timeout=120)
        client.register_plugin(WorkerSetup(), name=WorkerSetup.name)
        if self.warm_up:
            # imports in every worker while the client still hashes inputs (futures kept
            # until the first compute, so they are not cancelled)
            self._warm = [client.submit(_warm_up, workers=[w], allow_other_workers=False,
                                        pure=False, key=f"needle-id-warm-up-{w}")
                          for w in client.scheduler_info()["workers"]]
        return client

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (started on first use; waits for a :meth:`start` under way)."""
        if self._client is None:
            if self._starting is None:
                self._client = self._connect()
            else:
                th, self._starting = self._starting, None
                th.join()
                if isinstance(th.result, BaseException):
                    self.close()
                    raise th.result
                self._client = th.result
        return self._client

    def start(self) -> "DaskExecutor":
        """Start (or connect to) the cluster in the background and return at once.

        The workers spawn and import the stage code while this process goes on
        (``needle-id batch`` hashes the inputs meanwhile); the first use of
        :attr:`client` waits for them.
        """
        if self._client is None and self._starting is None:
            self._starting = _Starter(self._connect)
        return self

    @property
    def started(self) -> bool:
        """True once the client is connected or connecting."""
        return self._client is not None or self._starting is not None

    def compute(self, tasks: Mapping[str, Any],
                on_done: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
        from distributed import as_completed

        keys = list(tasks)
        futures = self.client.compute([tasks[k] for k in keys], optimize_graph=False)
        self._warm = []
        by_future = {f.key: k for f, k in zip(futures, keys)}
        out: dict[str, Any] = {}
        for fut in as_completed(futures):
            k = by_future[fut.key]
            value = fut.result() if fut.status == "finished" else fut.exception()
            out[k] = value
            if on_done is not None:
                on_done(k, value)
        return out

    @property
    def dashboard_link(self) -> str | None:
        if self._client is None:
            return None
        try:
            import bokeh  # noqa: F401  (the dashboard needs it)
        except ImportError:
            return None
        return self._client.dashboard_link

    @property
    def parallelism(self) -> int:
        """Workers of the local cluster; on an existing scheduler, the threads of its workers now."""
        if self.scheduler is None:
            return self.workers
        try:
            info = self.client.scheduler_info()["workers"].values()
            return max(1, sum(int(w.get("nthreads", 1)) for w in info))
        except Exception:  # noqa: BLE001 - only an ordering hint
            return 1

    @property
    def description(self) -> str:
        if self.scheduler is not None:
            return f"Dask scheduler {self.scheduler}"
        return f"Dask LocalCluster, {self.workers} worker process(es)" if self.processes else \
            f"Dask LocalCluster, {self.workers} worker thread(s)"

    def close(self) -> None:
        if self._starting is not None:          # a start under way: let it finish, then close it all
            th, self._starting = self._starting, None
            th.join()
            if not isinstance(th.result, BaseException):
                self._client = th.result
        self._warm = []
        if self._client is not None:
            self._client.close(timeout=20)
            self._client = None
        if self._cluster is not None:
            self._cluster.close(timeout=20)
            self._cluster = None
        if self._forked:
            from .worker import forkserver_release

            self._forked = False
            forkserver_release()


def default_workers() -> int:
    """Worker count for ``needle-id fit`` when none is given: one per idle core, at least 1.

    Idle cores are the cores minus the 1-minute load average, rounded.  A second
    worker only pays on a core nobody else is using: on this shared machine (load
    10-18 on 2 cores, CPU shared per session) 2 workers were no faster than 1 and
    paid a cluster start (``docs/scaling.md``); on an idle machine every core gets a
    worker.  ``1`` means the in-process executor (no Dask cluster).
    """
    n = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:  # pragma: no cover - not on Unix
        return n
    return max(1, min(n, int(n - load + 0.5)))


def make_executor(workers: int | None = None, scheduler: str | None = None, *,
                  dashboard: bool = True) -> Executor:
    """The executor for ``--workers N`` / ``--scheduler ADDRESS``.

    ``workers=1`` (and no scheduler) gives Dask's synchronous scheduler in this
    process; otherwise a :class:`DaskExecutor` (``workers=None``: one per core).
    """
    if scheduler is not None:
        return DaskExecutor(scheduler=scheduler, dashboard=dashboard)
    if workers == 1:
        return SyncExecutor()
    return DaskExecutor(workers, dashboard=dashboard)


#: Rough cost of a stage of each kind (s of one core, demo-sized dataset, quiet machine; only their
#: ratios matter): the weights of the critical-path priorities of :func:`stage_priorities`.
STAGE_COST_S: dict[str, float] = {"friction": 1.5, "relaxation": 1.0, "cutting": 1.1, "camera": 0.7,
                                  "track": 3.0, "final-fit": 4.0, "validation": 6.0}
#: Cost of a job's finish (report) task, and of a stage of any other kind.
FINISH_COST_S, OTHER_COST_S = 1.0, 1.0
#: Priority given up per group of jobs (tenths of a second of path: more than any job's longest
#: path), so that the groups of a batch run in list order (see :func:`stage_priorities`).
JOB_GROUP_STEP = 10 ** 4


def stage_priorities(stages: Sequence[Stage], finish: bool = True, job_index: int = 0,
                     group_size: int = 1) -> dict[str, int]:
    """Dask priority of each stage: the estimated length of the longest path from it to the job's end.

    A stage that many others wait for, through long stages, starts first (the camera
    and the force fits before the tracking, the tracking before a final fit).  Lengths
    are :data:`STAGE_COST_S` (tenths of a second).

    The jobs of a batch go in groups of ``group_size`` (the number of workers): job
    ``job_index`` is in group ``job_index // group_size``, and every stage of a group
    outranks every stage of the groups after it (:data:`JOB_GROUP_STEP`).  Within a
    group the datasets interleave by path length alone, so their chains of single
    stages (final fit, validation, report) run side by side on the workers instead
    of one dataset ending alone while the other workers idle; a worker with nothing
    of its group left takes the next group's stages.  The groups run in list order,
    so reports and catalogue rows arrive in turn.  Priorities only order tasks that
    are ready at the same time; results do not depend on them.
    """
    down: dict[str, list[str]] = {s.name: [] for s in stages}
    for s in stages:
        for d in s.depends_on:
            down.setdefault(d, []).append(s.name)
    path: dict[str, float] = {}
    for s in reversed(_order(stages)):
        after = max((path[d] for d in down[s.name]), default=FINISH_COST_S if finish else 0.0)
        path[s.name] = STAGE_COST_S.get(stage_kind(s.name), OTHER_COST_S) + after
    offset = _group_offset(job_index, group_size)
    return {n: int(round(10 * v)) - offset for n, v in path.items()}


def finish_priority(job_index: int = 0, group_size: int = 1) -> int:
    """Dask priority of a job's finish (report) task, in the terms of :func:`stage_priorities`."""
    return int(round(10 * FINISH_COST_S)) - _group_offset(job_index, group_size)


def _group_offset(job_index: int, group_size: int) -> int:
    """Priority offset of a job's group: the jobs of one group share it, later groups rank below."""
    return JOB_GROUP_STEP * (job_index // max(1, group_size))


def stage_kind(name: str) -> str:
    """The kind of a stage for progress bars: ``track-A01`` -> ``track``."""
    return "track" if name.startswith("track-") else name


@dataclass(frozen=True)
class GraphJob:
    """One stage graph (one dataset) of a Dask run.

    Parameters
    ----------
    label : str
        Unique name of the job (the dataset name in a batch).
    stages : sequence of Stage
        Its stages.
    out_dir : path
        Its output folder (stages go to ``out_dir/stages``).
    force : bool
        Recompute every stage.
    finish : callable, optional
        ``finish(outcomes) -> Any`` run as one more task after all stages (e.g.
        the report and the catalogue rows); it should not raise.
    """

    label: str
    stages: Sequence[Stage]
    out_dir: Path
    force: bool = False
    finish: Callable[[dict[str, StageOutcome]], Any] | None = None


@dataclass(frozen=True)
class JobResult:
    """Outcome of one :class:`GraphJob`: every stage, the input hashes and the finish task's value."""

    label: str
    outcomes: dict[str, StageOutcome]
    input_hashes: dict[str, str]
    finished: Any = None


class _StageTask:
    """What one stage task carries to its worker (a plain object, opaque to Dask)."""

    __slots__ = ("stage", "key", "folder", "known", "deps")

    def __init__(self, stage: Stage, key: str, folder: Path, known: dict[str, StageOutcome],
                 deps: tuple[str, ...]) -> None:
        self.stage, self.key, self.folder, self.known, self.deps = stage, key, folder, known, deps


#: (stage name, wall s, CPU s of the task's thread, start as Unix time) of every stage this process
#: ran as a task; read by ``benchmarks/bench_batch.py`` (``client.run``) to compare stage CPU times.
TASK_TIMES: list[tuple[str, float, float, float]] = []


def _run_stage_task(task: _StageTask, *pending: StageOutcome) -> StageOutcome:
    import time

    from .worker import worker_setup

    worker_setup()                      # (the plugin did it already; a no-op then)
    # Dask recomputes a task whose result was lost with its worker: the stage cache makes that free.
    hit = cached_outcome(task.stage, task.key, task.folder)
    if hit is not None:
        return hit
    upstream = dict(task.known)
    upstream.update(zip(task.deps, pending))
    t, w, c = time.time(), time.perf_counter(), time.thread_time()
    out = execute_stage(task.stage, task.key, task.folder, upstream)
    TASK_TIMES.append((task.stage.name, time.perf_counter() - w, time.thread_time() - c, t))
    return out


class _FinishTask:
    __slots__ = ("finish", "known", "names")

    def __init__(self, finish: Callable[[dict[str, StageOutcome]], Any],
                 known: dict[str, StageOutcome], names: tuple[str, ...]) -> None:
        self.finish, self.known, self.names = finish, known, names


def _run_finish_task(task: _FinishTask, *pending: Any) -> Any:
    outcomes = dict(task.known)
    for name, value in zip(task.names, pending):
        outcomes[name] = value
    try:
        return task.finish(outcomes)
    except Exception as exc:  # reported by the caller; never stops the other jobs
        return exc


def _lost(name: str, exc: BaseException) -> StageOutcome:
    return StageOutcome(name, "failed", None, 0.0,
                        f"stage {name!r} failed in Dask ({type(exc).__name__}: {exc}); its worker may have died")


def run_jobs(jobs: Sequence[GraphJob], executor: Executor | None = None, *,
             progress: Progress | None = None,
             on_finish: Callable[[str, Any], None] | None = None) -> dict[str, JobResult]:
    """Run several stage graphs as one Dask graph.

    Parameters
    ----------
    jobs : sequence of GraphJob
        The graphs (labels must be unique).
    executor : Executor, optional
        Default: :class:`SyncExecutor`.
    progress : callable, optional
        ``progress(label, stage_name, status)`` for every stage (cached ones first).
    on_finish : callable, optional
        ``on_finish(label, value)`` in this process as soon as a job's finish task
        is done (``value`` is what ``finish`` returned, or the exception).

    Returns
    -------
    dict
        Label to :class:`JobResult`.
    """
    import dask

    executor = executor or SyncExecutor()
    if len({j.label for j in jobs}) != len(jobs):
        raise ValueError("job labels must be unique")
    tasks: dict[str, Any] = {}
    owner: dict[str, tuple[str, str]] = {}        # task key -> (label, stage name or "")
    known: dict[str, dict[str, StageOutcome]] = {}
    pending_keys: dict[str, dict[str, str]] = {}
    hashes: dict[str, dict[str, str]] = {}
    finish_keys: dict[str, str] = {}

    def tell(label: str, name: str, status: str) -> None:
        if progress is not None:
            progress(label, name, status)

    group = executor.parallelism
    for index, job in enumerate(jobs):
        prio = stage_priorities(job.stages, job.finish is not None, index, group)
        root = Path(job.out_dir).resolve() / "stages"
        root.mkdir(parents=True, exist_ok=True)
        kn: dict[str, StageOutcome] = {}
        pend: dict[str, str] = {}
        delayed_of: dict[str, Any] = {}
        keys: dict[str, str] = {}
        hs: dict[str, str] = {}
        for st in _order(job.stages):
            bad_up = blocking_upstream(st, kn)
            if bad_up:
                kn[st.name] = skipped_outcome(st.name, bad_up, kn)
                tell(job.label, st.name, "skipped")
                continue
            try:
                key, h = stage_key_of(st, keys)
            except OSError as exc:
                kn[st.name] = StageOutcome(st.name, "failed", None, 0.0,
                                           f"stage {st.name!r} cannot read its input: {exc}")
                tell(job.label, st.name, "failed")
                continue
            keys[st.name] = key
            hs.update(h)
            folder = root / st.name
            hit = cached_outcome(st, key, folder, job.force)
            if hit is not None:
                kn[st.name] = hit
                tell(job.label, st.name, "cached")
                continue
            deps = tuple(d for d in st.depends_on if d in pend)
            task_key = f"{st.name}-{key}"
            n = 2
            while task_key in tasks:                  # the same content in two output folders
                task_key, n = f"{st.name}-{key}-{n}", n + 1
            spec = _StageTask(st, key, folder, {d: kn[d] for d in st.depends_on if d in kn}, deps)
            with dask.annotate(priority=prio[st.name]):
                d = dask.delayed(_run_stage_task, pure=False)(spec, *[delayed_of[x] for x in deps],
                                                              dask_key_name=task_key)
            delayed_of[st.name] = d
            tasks[task_key] = d
            owner[task_key] = (job.label, st.name)
            pend[st.name] = task_key
        known[job.label], pending_keys[job.label], hashes[job.label] = kn, pend, hs
        if job.finish is not None:
            names = tuple(pend)
            fkey = f"finish-{job.label}-{dask.base.tokenize(tuple(pend.values()), str(job.out_dir))}"
            with dask.annotate(priority=finish_priority(index, group)):
                tasks[fkey] = dask.delayed(_run_finish_task, pure=False)(
                    _FinishTask(job.finish, dict(kn), names), *[delayed_of[x] for x in names],
                    dask_key_name=fkey)
            owner[fkey] = (job.label, "")
            finish_keys[job.label] = fkey

    def on_done(task_key: str, value: Any) -> None:
        label, name = owner[task_key]
        if name:
            tell(label, name, value.status if isinstance(value, StageOutcome) else "failed")
        elif on_finish is not None:
            on_finish(label, value)

    values = executor.compute(tasks, on_done) if tasks else {}

    results: dict[str, JobResult] = {}
    for job in jobs:
        outcomes = dict(known[job.label])
        for st in _order(job.stages):
            tk = pending_keys[job.label].get(st.name)
            if tk is None:
                continue
            v = values.get(tk)
            if isinstance(v, StageOutcome):
                outcomes[st.name] = v
                continue
            bad_up = blocking_upstream(st, outcomes)
            outcomes[st.name] = skipped_outcome(st.name, bad_up, outcomes) if bad_up else \
                _lost(st.name, v if isinstance(v, BaseException) else RuntimeError(repr(v)))
        fk = finish_keys.get(job.label)
        fin = values.get(fk) if fk else None
        results[job.label] = JobResult(job.label, {s.name: outcomes[s.name] for s in job.stages},
                                       hashes[job.label], fin)
    return results
