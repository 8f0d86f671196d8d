"""How a batch is laid out on Dask: critical-path priorities, inner tasks, the workers' fast exit.

No cluster is started here: the priorities are read off the Dask graph that
``run_jobs`` hands to its executor, which then runs it in-process.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, Callable, Mapping

import pytest

from needle_id.pipeline import Stage
from needle_id.pipeline.executor import (JOB_GROUP_STEP, STAGE_COST_S, Executor, GraphJob, SyncExecutor,
                                         run_jobs, stage_priorities)


def _v(ctx):
    return {"v": 1}


def _dataset_stages() -> list[Stage]:
    """The shape of ``build_stages``: force fits, camera, tracking, final fit, validation."""
    tracks = [f"track-A{i}" for i in range(3)]
    return [Stage("friction", _v), Stage("relaxation", _v),
            Stage("cutting", _v, depends_on=("friction", "relaxation")), Stage("camera", _v),
            *[Stage(t, _v, depends_on=("camera",)) for t in tracks],
            Stage("final-fit", _v, depends_on=("friction", "relaxation", "cutting", *tracks)),
            Stage("validation", _v, depends_on=("final-fit", "friction", "relaxation", "cutting", *tracks))]


def test_priorities_are_the_longest_path_to_the_end_of_the_job():
    p = stage_priorities(_dataset_stages())
    tail = STAGE_COST_S["final-fit"] + STAGE_COST_S["validation"] + 1.0       # + the report task
    assert p["validation"] == round(10 * (STAGE_COST_S["validation"] + 1.0))
    assert p["final-fit"] == round(10 * tail)
    assert p["track-A0"] == round(10 * (STAGE_COST_S["track"] + tail))
    assert p["camera"] == round(10 * (STAGE_COST_S["camera"] + STAGE_COST_S["track"] + tail))
    # what others wait for, through long stages, goes first
    assert p["camera"] > p["track-A1"] > p["cutting"] > p["final-fit"] > p["validation"]
    assert p["friction"] > p["cutting"] and p["relaxation"] > p["cutting"]
    # jobs go in groups of the workers' number: one group shares its priorities (its datasets
    # interleave, their final fits run side by side), and every stage of a group outranks the
    # next group's, so groups run in list order
    assert stage_priorities(_dataset_stages(), job_index=1, group_size=2) == p
    later = stage_priorities(_dataset_stages(), job_index=2, group_size=2)
    assert min(p.values()) > max(later.values())
    assert all(p[n] - later[n] == p["camera"] - later["camera"] for n in p)
    one_by_one = [stage_priorities(_dataset_stages(), job_index=i) for i in range(3)]
    assert min(one_by_one[0].values()) > max(one_by_one[1].values()) > max(one_by_one[2].values())


class _Recording(Executor):
    """Runs the graph in-process and keeps the priority annotation of every task."""

    def __init__(self) -> None:
        self.priority: dict[str, Any] = {}

    def compute(self, tasks: Mapping[str, Any],
                on_done: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
        for key, d in tasks.items():
            for layer in d.__dask_graph__().layers.values():
                if key in layer:
                    self.priority[key] = (layer.annotations or {}).get("priority")
        return SyncExecutor().compute(tasks, on_done)


def test_run_jobs_annotates_every_task_and_the_results_do_not_change(tmp_path):
    jobs = [GraphJob(f"d{i}", tuple(_dataset_stages()), tmp_path / f"d{i}", finish=lambda o: len(o))
            for i in range(2)]
    ex = _Recording()
    out = run_jobs(jobs, ex)
    plain = run_jobs([GraphJob(j.label, j.stages, tmp_path / "plain" / j.label, finish=j.finish) for j in jobs])
    assert {k: {n: (o.status, o.result) for n, o in r.outcomes.items()} for k, r in out.items()} == \
        {k: {n: (o.status, o.result) for n, o in r.outcomes.items()} for k, r in plain.items()}
    assert {o.status for r in out.values() for o in r.outcomes.values()} == {"done"}
    assert all(r.finished == 9 for r in out.values())
    assert len(ex.priority) == 2 * (9 + 1) and None not in ex.priority.values()
    by = {k.split("-")[1]: v for k, v in ex.priority.items() if k.startswith("finish-")}
    # the in-process executor runs one task at a time: groups of one job, in list order
    assert by["d0"] == 10 and by["d1"] == 10 - JOB_GROUP_STEP                  # the report tasks: 1 s of path


class _TwoWide(_Recording):
    @property
    def parallelism(self) -> int:
        return 2


def test_a_group_of_jobs_as_wide_as_the_executor_shares_its_priorities(tmp_path):
    jobs = [GraphJob(f"d{i}", tuple(_dataset_stages()), tmp_path / f"d{i}", finish=lambda o: len(o))
            for i in range(3)]
    ex = _TwoWide()
    run_jobs(jobs, ex)
    fin = {k.split("-")[1]: v for k, v in ex.priority.items() if k.startswith("finish-")}
    assert fin["d0"] == fin["d1"] == 10 and fin["d2"] == 10 - JOB_GROUP_STEP


def test_inner_tasks_outrank_every_stage():
    from needle_id.pipeline.batch import INNER_PRIORITY

    assert INNER_PRIORITY > max(stage_priorities(_dataset_stages()).values())


@pytest.mark.parametrize("status, closing", [("running", False), ("closing", True), ("closing_gracefully", True)])
def test_a_local_worker_exits_fast_only_when_it_is_closing(monkeypatch, status, closing):
    from distributed.core import Status

    from needle_id.pipeline import worker

    monkeypatch.setattr(worker, "_CLOSING", False)
    worker.WorkerSetup().teardown(SimpleNamespace(status=getattr(Status, status)))
    assert worker._CLOSING is closing
    exits: list[int] = []
    monkeypatch.setattr(worker.os, "_exit", exits.append)
    monkeypatch.setattr("logging.shutdown", lambda: None)
    worker._exit_fast()
    assert exits == ([0] if closing else [])


def _runtime_config() -> dict:
    import dask

    from needle_id.pipeline.worker import QUIET_RUNTIME

    return {k: dask.config.get(k) for k in QUIET_RUNTIME}


def test_the_local_cluster_runs_with_the_quiet_runtime(cluster):
    from needle_id.pipeline.worker import QUIET_RUNTIME

    # Dask's default background work (profiler, 20 ms tick, monitors) cost 4.2 % of a core, these 1.0 %
    assert list(cluster.client.run(_runtime_config).values()) == [QUIET_RUNTIME, QUIET_RUNTIME]
