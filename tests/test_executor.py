"""Stage graphs on Dask: a LocalCluster on loopback with 2 worker processes, and the synchronous scheduler.

The stage functions here are tiny; what is tested is the execution: parallelism,
failure isolation, a worker killed mid-run, and resuming from the stage cache.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from needle_id.pipeline import Stage, run_stages
from needle_id.pipeline.executor import DaskExecutor, GraphJob, SyncExecutor, make_executor, run_jobs

pytestmark = pytest.mark.timeout(240)


def _wait_for(path: Path, timeout: float = 30.0) -> bool:
    t = time.monotonic()
    while not path.exists():
        if time.monotonic() - t > timeout:
            return False
        time.sleep(0.02)
    return True


def _rendezvous(me: str, other: str, folder: str):
    def run(ctx):
        Path(folder, me).write_text(str(os.getpid()))
        return {"pid": os.getpid(), "met": _wait_for(Path(folder, other), 30.0)}
    return run


def _value(v):
    def run(ctx):
        return {"v": v}
    return run


def _add(ctx):
    return {"v": sum(r["v"] for r in ctx.upstream.values())}


def _broken(ctx):
    raise ValueError("bad value in the input")


def _kill_once(marker: str, wait_for: str):
    def run(ctx):
        if not Path(marker).exists():
            Path(marker).write_text("x")
            _wait_for(Path(wait_for), 30.0)      # die mid-run: after another stage has finished
            os.kill(os.getpid(), signal.SIGKILL)
        return {"v": 100}
    return run


def _slow_value(v, seconds):
    def run(ctx):
        time.sleep(seconds)
        return {"v": v}
    return run


def test_independent_stages_run_at_the_same_time_on_two_workers(cluster, tmp_path):
    stages = [Stage("left", _rendezvous("left", "right", str(tmp_path))),
              Stage("right", _rendezvous("right", "left", str(tmp_path)))]
    out = run_stages(stages, tmp_path / "run", executor=cluster)
    assert out["left"].status == out["right"].status == "done"
    assert out["left"].result["met"] and out["right"].result["met"]   # both were running together
    assert out["left"].result["pid"] != out["right"].result["pid"] != os.getpid()


def test_same_outcomes_and_cache_in_both_executors(cluster, tmp_path):
    def graph():
        return [Stage("a", _value(2)), Stage("b", _value(3)), Stage("sum", _add, depends_on=("a", "b")),
                Stage("bad", _broken, describe="file bad.csv"),
                Stage("after-bad", _add, depends_on=("bad", "a")),
                Stage("after-after", _add, depends_on=("after-bad",))]
    sync = run_stages(graph(), tmp_path / "sync")
    dask = run_stages(graph(), tmp_path / "dask", executor=cluster)
    for out in (sync, dask):
        assert out["sum"].result == {"v": 5} and out["sum"].status == "done"
        assert out["bad"].status == "failed"
        assert "stage 'bad' failed (input: file bad.csv): bad value in the input" in out["bad"].message
        assert out["after-bad"].status == "skipped" and "bad" in out["after-bad"].message
        assert out["after-after"].status == "skipped"
        assert (tmp_path / ("sync" if out is sync else "dask") / "stages/sum/stage.json").exists()
        assert not (tmp_path / ("sync" if out is sync else "dask") / "stages/bad").exists()
    again = run_stages(graph(), tmp_path / "dask", executor=cluster)
    assert {n: o.status for n, o in again.items() if n in ("a", "b", "sum")} == dict.fromkeys("a b sum".split(),
                                                                                           "cached")
    assert again["bad"].status == "failed"          # a failed stage is retried, not cached


def test_many_jobs_one_graph_with_a_broken_one(cluster, tmp_path):
    jobs = []
    for name in ("d1", "d2", "d3"):
        stages = [Stage("x", _value(1)), Stage("y", _value(2)),
                  Stage("fit", _broken if name == "d2" else _add, depends_on=("x", "y"), describe=f"{name} data")]
        jobs.append(GraphJob(name, stages, tmp_path / name))
    seen = []
    res = run_jobs(jobs, cluster, progress=lambda label, st, status: seen.append((label, st, status)))
    assert res["d1"].outcomes["fit"].result == {"v": 3} and res["d3"].outcomes["fit"].status == "done"
    assert res["d2"].outcomes["fit"].status == "failed" and "d2 data" in res["d2"].outcomes["fit"].message
    assert sorted(seen) == sorted((j, s, "failed" if (j, s) == ("d2", "fit") else "done")
                                  for j in ("d1", "d2", "d3") for s in ("x", "y", "fit"))


def test_a_killed_worker_loses_nothing_and_its_task_is_retried(cluster, tmp_path):
    marker = tmp_path / "killed-once"
    stages = [Stage("quick", _value(1)),
              Stage("victim", _kill_once(str(marker), str(tmp_path / "run/stages/quick/stage.json"))),
              Stage("total", _add, depends_on=("quick", "victim"))]
    out = run_stages(stages, tmp_path / "run", executor=cluster)
    assert marker.exists()                                  # the worker really died once
    assert {o.status for o in out.values()} == {"done"} and out["total"].result == {"v": 101}
    cluster.client.wait_for_workers(2, timeout=60)          # the nanny restarted it


def test_a_task_that_keeps_killing_workers_fails_alone_and_the_rerun_completes_only_it(tmp_path):
    import dask
    import distributed  # noqa: F401  (its config must exist before dask.config.set changes it)

    marker = tmp_path / "killed-once"
    first_done = tmp_path / "run/stages/s0/stage.json"

    def graph():
        return [*(Stage(f"s{i}", _slow_value(i, 0.2)) for i in range(4)),
                Stage("victim", _kill_once(str(marker), str(first_done))),
                Stage("after-victim", _add, depends_on=("victim", "s1")),
                Stage("after-s", _add, depends_on=("s2", "s3"))]
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        ex = DaskExecutor(workers=2, dashboard=False)
        try:
            first = run_stages(graph(), tmp_path / "run", executor=ex)
        finally:
            ex.close()
    assert marker.exists()
    assert first["victim"].status == "failed" and "KilledWorker" in first["victim"].message
    assert first["after-victim"].status == "skipped"
    finished = {n for n, o in first.items() if o.status == "done"}
    assert "s0" in finished             # the victim died after s0 was committed (others may die with it)
    for n in finished:                                      # committed, not lost with the worker
        assert (tmp_path / "run/stages" / n / "stage.json").exists()
    with make_executor(workers=2, dashboard=False) as ex2:
        second = run_stages(graph(), tmp_path / "run", executor=ex2)
    cached = {n for n, o in second.items() if o.status == "cached"}
    assert cached >= finished           # (a stage committed just before its worker died is cached too)
    assert {n for n, o in second.items() if o.status == "done"} == set(second) - cached
    assert {"victim", "after-victim"} <= set(second) - cached
    assert second["after-victim"].result == {"v": 101}


def test_make_executor_choices():
    assert isinstance(make_executor(workers=1), SyncExecutor)
    ex = make_executor(workers=2, dashboard=False)
    assert isinstance(ex, DaskExecutor) and not ex.started and ex.workers == 2
    assert isinstance(make_executor(scheduler="tcp://127.0.0.1:1"), DaskExecutor)
    with pytest.raises(ValueError):
        DaskExecutor(workers=0)


def test_all_cached_starts_no_cluster(tmp_path):
    stages = [Stage("a", _value(1)), Stage("b", _add, depends_on=("a",))]
    run_stages(stages, tmp_path / "run")
    ex = DaskExecutor(workers=2, dashboard=False)
    out = run_stages(stages, tmp_path / "run", executor=ex)
    assert {o.status for o in out.values()} == {"cached"} and not ex.started
    ex.close()


def test_an_existing_scheduler_is_the_same_code_path(cluster, tmp_path):
    address = cluster.client.scheduler.address
    with make_executor(scheduler=address) as ex:
        out = run_stages([Stage("a", _value(2)), Stage("b", _add, depends_on=("a",))], tmp_path / "run",
                         executor=ex)
        assert ex.description == f"Dask scheduler {address}"
    assert out["b"].result == {"v": 2} and out["b"].status == "done"
    assert cluster.client.status == "running"           # closing our client left the cluster alone


def _worker_state():
    import cv2

    from needle_id.pipeline import worker

    return dict(setup=worker._SETUP_DONE, malloc=os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                omp=os.environ.get("OMP_NUM_THREADS"), numba=os.environ.get("NUMBA_NUM_THREADS"),
                cv2=cv2.getNumThreads())


def test_local_workers_have_one_thread_and_plain_malloc(cluster):
    # distributed's default MALLOC_TRIM_THRESHOLD_ made stage code page-fault (docs/scaling.md)
    states = list(cluster.client.run(_worker_state).values())
    assert len(states) == 2
    for st in states:
        assert st["malloc"] is None and st["omp"] == "1" and st["numba"] == "1" and st["cv2"] == 1
        assert st["setup"]["on_worker"] and not st["setup"]["malloc_adjusted"]


def _process_origin() -> dict:
    import sys

    ppid = os.getppid()
    server_env = dict(e.split(b"=", 1) for e in Path(f"/proc/{ppid}/environ").read_bytes().split(b"\0") if b"=" in e)
    return dict(preloaded="needle_id.pipeline.worker_preload" in sys.modules, ppid=ppid,
                server_cmd=Path(f"/proc/{ppid}/cmdline").read_bytes(),
                server_blas=server_env.get(b"OPENBLAS_NUM_THREADS"), server_omp=server_env.get(b"OMP_NUM_THREADS"))


def _busy_cpu(seconds: float) -> float:
    import resource

    t = time.process_time()
    while time.process_time() - t < seconds:
        pass
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads /proc (Linux)")
def test_local_workers_are_forks_of_a_server_that_imported_the_stage_code_and_is_reaped_at_close():
    import resource

    from needle_id.pipeline import worker

    users = worker._FORKSERVER_USERS
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with DaskExecutor(workers=1, dashboard=False) as ex:
        # each spawned worker imported numpy/scipy/numba/lmfit/needle-id itself (~2.6 s CPU, docs/scaling.md)
        st = ex.client.submit(_process_origin, pure=False).result()
        assert st["preloaded"] and st["ppid"] != os.getpid() and b"forkserver" in st["server_cmd"]
        # the server imported numpy with the workers' one-thread limits
        assert st["server_blas"] == b"1" and st["server_omp"] == b"1"
        assert worker._FORKSERVER_USERS == users + 1
        used = ex.client.submit(_busy_cpu, 0.5, pure=False).result()
    server = st["ppid"]
    assert worker._FORKSERVER_USERS == users
    if users == 0:   # no other cluster of this process keeps it running (run alone, or first)
        with pytest.raises(ProcessLookupError):
            os.kill(server, 0)
        # the server and the worker it forked were waited for: their CPU counts as this process's children's
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        assert after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime >= used


def test_workers_of_an_existing_cluster_get_their_malloc_thresholds_restored():
    from distributed import Client, LocalCluster

    # a cluster started by someone else, with distributed's default nanny environment
    with LocalCluster(n_workers=1, threads_per_worker=1, host="127.0.0.1", dashboard_address=None) as lc, \
            Client(lc) as c:
        assert list(c.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").values()) == ["65536"]
        with make_executor(scheduler=lc.scheduler_address) as ex:
            ex.start()
            (st,) = ex.client.run(_worker_state).values()
    assert st["setup"]["malloc_adjusted"] and st["cv2"] == 1


def test_the_in_process_executor_leaves_this_process_alone():
    from needle_id.pipeline.worker import worker_setup

    assert worker_setup() == {"on_worker": False}


def test_default_workers_is_one_per_idle_core(monkeypatch):
    from needle_id.pipeline import executor

    monkeypatch.setattr(executor.os, "cpu_count", lambda: 2)
    for load, n in ((0.0, 2), (0.4, 2), (0.6, 1), (1.4, 1), (12.0, 1)):
        monkeypatch.setattr(executor.os, "getloadavg", lambda load=load: (load, load, load))
        assert executor.default_workers() == n
    assert isinstance(make_executor(executor.default_workers()), SyncExecutor)   # busy: in process
