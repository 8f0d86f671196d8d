"""One stage function in a plain process against inside a Dask worker: CPU, page faults, wall.

Usage (from the repository root; ~5 min on a shared 2-core machine)::

    nice -n 10 python benchmarks/bench_worker_stage.py [--work DIR] [--stages relaxation,track-ins-v10-r1,cutting]

Uses the first small dataset of ``benchmarks/bench_batch.py`` (made there once, in the
same ``--work``).  Its upstream stages are computed once; then each named stage
function is called ``--repeats`` times (after one warm-up call, reported apart) in
three places, each in a fresh process:

* ``plain``   -- this process, no Dask;
* ``dask``    -- a 1-worker ``LocalCluster`` with distributed's default nanny
  environment (``MALLOC_TRIM_THRESHOLD_=65536``, BLAS on one thread);
* ``needle``  -- :class:`needle_id.pipeline.executor.DaskExecutor` (its worker
  environment and :class:`needle_id.pipeline.worker.WorkerSetup`).

Printed per stage (medians): wall, CPU of the whole process, user and system CPU of
the thread that ran the stage, its minor page faults.  CPU times and page faults
hardly depend on the machine's load; the wall times do.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def prepare(work: Path) -> tuple[dict, dict, Path]:
    """Stages of the first small dataset, with every stage's outcome (computed once, cached)."""
    from benchmarks.bench_batch import PIPELINE, make_datasets
    from needle_id.data import open_dataset
    from needle_id.pipeline.config import load_pipeline
    from needle_id.pipeline.runner import _order, cached_outcome, execute_stage, stage_key_of
    from needle_id.pipeline.stages import build_stages

    (ds_dir,) = make_datasets(work, 1)
    pipe = work / "bench-pipeline.toml"
    if not pipe.exists():
        pipe.write_text(PIPELINE)
    ds = open_dataset(ds_dir)
    out = work / "worker-stage" / ds.name
    stages = build_stages(ds, load_pipeline(pipe), out)
    keys: dict = {}
    outcomes: dict = {}
    for st in _order(stages):
        keys[st.name] = stage_key_of(st, keys)[0]
        folder = out / "stages" / st.name
        outcomes[st.name] = cached_outcome(st, keys[st.name], folder) or \
            execute_stage(st, keys[st.name], folder, outcomes)
    return {s.name: s for s in stages}, outcomes, out


def time_stage(st, outcomes: dict, out: Path, reps: int) -> list[dict]:
    """Call the stage function ``reps`` times here; what each call cost."""
    from needle_id.pipeline.runner import StageContext

    results = {d: outcomes[d].result for d in st.depends_on}
    rows = []
    for _ in range(reps):
        tmp = Path(tempfile.mkdtemp(prefix="stage-"))
        p0, t0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_THREAD)
        w = time.perf_counter()
        st.func(StageContext(st.name, st.settings, results, tmp, {d: out / "stages" / d for d in st.depends_on}))
        wall = time.perf_counter() - w
        p1, t1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_THREAD)
        shutil.rmtree(tmp, ignore_errors=True)
        rows.append(dict(wall=wall, process_cpu=p1.ru_utime + p1.ru_stime - p0.ru_utime - p0.ru_stime,
                         user=t1.ru_utime - t0.ru_utime, sys=t1.ru_stime - t0.ru_stime,
                         minflt=t1.ru_minflt - t0.ru_minflt))
    return rows


def measure(where: str, work: Path, names: list[str], reps: int) -> dict:
    stages, outcomes, out = prepare(work)
    res: dict = {}
    if where == "plain":
        for n in names:
            res[n] = dict(first=time_stage(stages[n], outcomes, out, 1)[0],
                          rows=time_stage(stages[n], outcomes, out, reps))
        return res
    if where == "dask":
        from distributed import Client, LocalCluster

        cm = LocalCluster(n_workers=1, threads_per_worker=1, host="127.0.0.1", dashboard_address=None)
        client = Client(cm)
    else:
        from needle_id.pipeline.executor import DaskExecutor

        cm = DaskExecutor(workers=1, dashboard=False)
        client = cm.client
    try:
        for n in names:
            first = client.submit(time_stage, stages[n], outcomes, out, 1, pure=False).result()[0]
            res[n] = dict(first=first)
        for n in names:
            res[n]["rows"] = client.submit(time_stage, stages[n], outcomes, out, reps, pure=False).result()
        res["_env"] = list(client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").values())
    finally:
        if where == "dask":
            client.close()
        cm.close()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "needle-id-bench-batch")
    ap.add_argument("--stages", default="relaxation,track-ins-v10-r1,cutting")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--where", choices=("plain", "dask", "needle"), default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    names = args.stages.split(",")
    if args.where is not None:
        print(json.dumps(measure(args.where, args.work, names, args.repeats)))
        return
    print(f"stage functions in a plain process vs a Dask worker; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores; medians of {args.repeats} calls after a warm-up call", flush=True)
    got = {}
    for where in ("plain", "dask", "needle"):
        r = subprocess.run([sys.executable, __file__, "--where", where, "--work", str(args.work), "--stages",
                            args.stages, "--repeats", str(args.repeats)], cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"{where} failed:\n{r.stderr[-3000:]}")
        got[where] = json.loads(r.stdout.strip().splitlines()[-1])
    label = dict(plain="plain process", dask="Dask worker, default nanny env",
                 needle="needle-id DaskExecutor worker")
    for n in names:
        print(f"\n{n}:")
        base = statistics.median(x["process_cpu"] for x in got["plain"][n]["rows"])
        for where in ("plain", "dask", "needle"):
            rows = got[where][n]["rows"]
            med = {k: statistics.median(x[k] for x in rows) for k in rows[0]}
            print(f"  {label[where]:>31}: wall {med['wall']:5.2f} s, process CPU {med['process_cpu']:5.2f} s "
                  f"({med['process_cpu'] / base:.2f}x plain), thread user {med['user']:5.2f} s, "
                  f"sys {med['sys']:5.2f} s, minor faults {med['minflt']:7.0f}; "
                  f"first call CPU {got[where][n]['first']['process_cpu']:.2f} s")
    print(f"\nMALLOC_TRIM_THRESHOLD_ in the worker: default nanny {got['dask']['_env']}, "
          f"needle-id {got['needle']['_env']}; load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
