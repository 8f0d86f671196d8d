"""Batch processing on Dask: 1 vs 2 workers, Dask's overhead against a plain loop, robust to load.

Usage (from the repository root; ~10-20 min on a shared 2-core machine)::

    nice -n 10 python benchmarks/bench_batch.py [--work DIR] [--n 8] [--repeats 3]
                                                [--modes plain,sync,w1,w1t,w2] [--demo]

The quiet measurement (the figures in README and docs/scaling.md): on an otherwise idle
machine (``uptime``: load average well under 1; nothing else running, since with
``sched_autogroup`` every busy session takes an equal share of the cores and a second
worker gains nothing), from the repository root::

    python benchmarks/bench_batch.py --n 8 --repeats 3 --modes plain,w1,w2   # the targets, ~10 min
    python benchmarks/bench_batch.py --n 4 --repeats 3 --modes plain,w1,w2   # the earlier batch size
    python benchmarks/bench_batch.py --n 8 --repeats 3                       # all five modes

It prints the medians, the speed-up 1 -> 2 workers and the Dask overhead with the
per-round (paired) ratios, the CPU of 2 workers against 1, and the load average before
and after each run: a round whose load grew is not a quiet round.  The datasets are
synthesised once into ``--work`` (default under the temporary folder) and reused.

Batch size: ``--n 8`` by default (was 4, the issue's minimum): users reprocess whole
collections, and on 4 datasets of ~8 s each the cluster's start and the last dataset's
final fit are a large part of the wall time; ``--n 4`` still runs the earlier size.

1. Makes ``--n`` (>= 4) small virtual-rig datasets once (kept in ``--work``) with
   ``needle-id dataset synth`` from ``datasets/truth/demo-gelatin.toml`` with a
   reduced protocol (4 insertions of 60 mm, 4 cutting runs, 2 relaxations, a 60 s
   friction sweep), seeds 1..n, and a light pipeline (1 start, no profile intervals).
2. Fits them all, cold, five ways, each in a fresh process (which pays its own
   imports and cluster start): ``plain`` -- a sequential loop calling the runner's
   stage functions one after the other, no Dask; ``sync`` -- ``run_batch(workers=1)``,
   what ``needle-id batch --workers 1`` runs (Dask's synchronous scheduler in-process);
   ``w1`` -- ``run_batch`` on a 1-worker LocalCluster; ``w1t`` -- the same with the
   worker a thread of the client process (``processes=False``); ``w2`` -- on 2 workers.
   Fair settings: wherever stage code runs (the process of plain/sync/w1t, the worker
   processes) it has a local worker's environment (``WORKER_ENV``: one BLAS/numba
   thread) and ``worker_setup`` (one OpenCV thread); the settings seen inside a task are
   printed per mode (``runtime_settings``), and plain/sync import the stage code first
   as a worker's warm-up does.
   The modes are interleaved ``--repeats`` times (round r runs them in a rotated
   order) so that a change of load hits all of them; medians are printed, and the
   ratios within each round (paired) as well.
3. For every run: wall time, the CPU time of the whole process tree (client,
   scheduler, workers; from ``RUSAGE_CHILDREN``), the load average before and
   after, per stage the wall and the CPU time of the thread that ran it, and where
   the wall time goes (before the first stage starts, the stages, after the last
   one, closing the cluster).
   CPU times hardly depend on the load; with them, the per-stage table says
   whether a stage costs the same inside a worker as in the plain loop, and the
   concurrency (sum of stage walls / batch wall) whether 2 workers overlap.
4. ``--demo``: ``needle-id fit datasets/demo-gelatin`` cold and cached on 2 workers,
   peak RSS of client and workers.

Times are wall-clock on a shared machine: compare ratios of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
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

PROTOCOL = """[protocol]
insertion_depth_mm = 60.0
pre_s = 0.5
post_s = 0.3
calibration = true

[protocol.friction]
trials = 1
f_start_Hz = 0.05
f_end_Hz = 0.2
duration_s = 60.0
amplitude_mm = 10.0
mean_depth_mm = 40.0
pre_velocity_mm_s = 10.0

[protocol.cutting]
velocities_mm_s = [5.0, 10.0, 20.0, 40.0]
trials = 1
depth_mm = 30.0
needle_length_mm = 60.0

[protocol.relaxation]
depths_mm = [5.0, 10.0]
velocity_mm_s = 10.0
hold_s = 20.0
""" + "".join(f"\n[[protocol.insertions]]\nvelocity_mm_s = {v}\nrepeats = 1\n" for v in (10.0, 20.0, 50.0, 30.0))

PIPELINE = """schema = "needle-id pipeline 1"
name = "bench-small"
description = "paper protocol with one start and no profile intervals (benchmark)"
[calibration]
velocities_mm_s = [10.0, 20.0, 50.0]
rotations = false
template = false
[fit]
free = ["stiffness_Ks_N_m2", "damping_Cs_Ns_m2"]
n_modes = 4
step_mm = 0.5
entry = "ramped"
n_starts = 1
seed = 0
profile_intervals = false
grid_step_mm = 2.0
min_depth_mm = 3.0
[tracking]
axis = "auto"
"""


def small_truth(name: str) -> str:
    """The demo truth with the reduced protocol above (and a coarser truth simulation)."""
    src = (ROOT / "datasets/truth/demo-gelatin.toml").read_text()
    head = src.split("[protocol]")[0]
    head = re.sub(r'^name = ".*"$', f'name = "{name}"', head, count=1, flags=re.M)
    head = head.replace("n_poses = 10", "n_poses = 6").replace("n_modes = 8", "n_modes = 6") \
        .replace("step_m = 5.0e-5", "step_m = 1.0e-4")
    return head + PROTOCOL


def make_datasets(work: Path, n: int) -> list[Path]:
    """The small datasets (synthesised once)."""
    out = []
    for i in range(1, n + 1):
        d = work / f"small-{i}"
        if not (d / "manifest.toml").exists():
            truth = work / f"small-{i}.toml"
            truth.write_text(small_truth(f"small-{i}"))
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "needle_id.cli", "dataset", "synth", "--truth", str(truth),
                            "--out", str(d), "--seed", str(i)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
            print(f"  synthesised {d} in {time.perf_counter() - t:.0f} s", flush=True)
        out.append(d)
    return out


def plain_loop(datasets: list[Path], pipeline: Path, out: Path) -> list[tuple[str, float, float]]:
    """Every stage of every dataset, one after the other, no Dask (the pre-Dask runner).

    Returns (stage, wall s, thread CPU s, start Unix time) of every stage.
    """
    from needle_id.data import open_dataset
    from needle_id.pipeline.batch import _finish, _input_hash
    from needle_id.pipeline.catalogue import create_catalogue, write_records
    from needle_id.pipeline.config import load_pipeline
    from needle_id.pipeline.runner import _order, execute_stage, stage_key_of
    from needle_id.pipeline.stages import build_stages

    times = []
    cfg = load_pipeline(pipeline)
    create_catalogue(out / "catalogue.sqlite")
    for d in datasets:
        ds = open_dataset(d)
        o = (out / ds.name).resolve()
        stages = build_stages(ds, cfg, o)
        keys, outcomes = {}, {}
        for st in _order(stages):
            keys[st.name] = stage_key_of(st, keys)[0]
            t, w, c = time.time(), time.perf_counter(), time.thread_time()
            outcomes[st.name] = execute_stage(st, keys[st.name], o / "stages" / st.name, outcomes)
            times.append((st.name, time.perf_counter() - w, time.thread_time() - c, t))
            assert outcomes[st.name].status == "done", outcomes[st.name].message
        res = _finish(ds, cfg, o, _input_hash(ds, stages), None, outcomes)
        write_records(out / "catalogue.sqlite", res["rows"])
    return times


def batch(datasets: list[Path], pipeline: Path, out: Path, workers: int,
          processes: bool = True) -> tuple[list, float, list]:
    """``run_batch`` on a ``workers``-worker LocalCluster: stage times, when ``run_batch`` returned,
    and the runtime settings seen inside a task on each worker.

    ``processes=False``: the workers are threads of this process (``w1t``).

    The executor is started by ``run_batch`` itself (in the background, first thing), as
    ``needle-id batch`` does; nothing here waits for the cluster before that.
    """
    from needle_id.pipeline import executor
    from needle_id.pipeline.batch import run_batch
    from needle_id.pipeline.executor import DaskExecutor

    with DaskExecutor(workers=workers, processes=processes, dashboard=False) as ex:
        run = run_batch(datasets, pipeline, out, executor=ex, progress=False)
        end = time.time()
        times = [t for v in ex.client.run(lambda: executor.TASK_TIMES).values() for t in v]
        settings = _task_settings(ex.client, workers)
    assert run.ok, [d.errors for d in run.datasets]
    return times, end, settings


def sync_batch(datasets: list[Path], pipeline: Path, out: Path) -> tuple[list, float, list]:
    """``run_batch(workers=1)``, i.e. ``needle-id batch --workers 1``: Dask's synchronous scheduler
    in this process, no cluster (with a worker's OpenCV threads, like the plain loop)."""
    from needle_id.pipeline import executor
    from needle_id.pipeline.batch import run_batch
    from needle_id.pipeline.worker import _warm_up, runtime_settings, worker_setup

    worker_setup(on_worker=True)
    _warm_up()
    executor.TASK_TIMES.clear()
    run = run_batch(datasets, pipeline, out, workers=1, progress=False)
    end = time.time()
    assert run.ok, [d.errors for d in run.datasets]
    return list(executor.TASK_TIMES), end, [runtime_settings()]


def _settings_in_task() -> dict:
    from needle_id.pipeline.worker import runtime_settings

    return runtime_settings()


def _task_settings(client, workers: int) -> list:
    """:func:`~needle_id.pipeline.worker.runtime_settings` inside a task on every worker."""
    addrs = list(client.scheduler_info()["workers"])[:workers]
    futs = [client.submit(_settings_in_task, workers=[a], allow_other_workers=False, pure=False) for a in addrs]
    return client.gather(futs)


def demo_part(work: Path) -> dict:
    """Cold and cached 'needle-id fit' of the demo on 2 workers, peak RSS (run in a fresh process)."""
    from needle_id.pipeline.executor import DaskExecutor
    from needle_id.pipeline.fit import run_fit

    out = work / "demo"
    shutil.rmtree(out, ignore_errors=True)

    def peak_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    ex = DaskExecutor(workers=2, dashboard=False)
    try:
        t = time.perf_counter()
        cold = run_fit(ROOT / "datasets/demo-gelatin", None, out, progress=False, executor=ex)
        t_cold = time.perf_counter() - t
        workers_mb = sorted(ex.client.run(peak_mb).values())
    finally:
        ex.close()
    assert cold.ok, [o.message for o in cold.failures()]
    ex = DaskExecutor(workers=2, dashboard=False)
    t = time.perf_counter()
    cached = run_fit(ROOT / "datasets/demo-gelatin", None, out, progress=False, executor=ex)
    t_cached = time.perf_counter() - t
    started = ex.started
    ex.close()
    stage_s = {n: o.seconds for n, o in cold.outcomes.items()}
    return dict(cold_s=t_cold, cached_s=t_cached, cached_started_cluster=started,
                n_cached=sum(o.status == "cached" for o in cached.outcomes.values()),
                client_peak_rss_mb=peak_mb(), worker_peak_rss_mb=workers_mb,
                track_stage_s_sum=sum(v for k, v in stage_s.items() if k.startswith("track-")),
                stage_s=stage_s)


def same_catalogues(work: Path, modes: list[str], repeats: int) -> str:
    """Whether every run's catalogue holds the same rows (values, standard errors, intervals)."""
    import sqlite3

    import pandas as pd

    cols = ["dataset", "pipeline", "parameter", "kind", "value", "value_text", "stderr", "ci_low", "ci_high",
            "unit", "identifiable", "obtained", "input_hash"]
    frames = {}
    for m in modes:
        for r in range(repeats):
            with sqlite3.connect(work / f"{m}-r{r}" / "catalogue.sqlite") as con:
                df = pd.read_sql("select * from parameters", con)
            frames[f"{m}-r{r}"] = df[cols].sort_values(["dataset", "parameter"]).reset_index(drop=True)
    ref_name, ref = next(iter(frames.items()))
    bad = [n for n, df in frames.items() if not df.equals(ref)]
    return (f"the {len(frames)} catalogues hold the same {len(ref)} rows (values, stderr, intervals, input hashes)"
            if not bad else f"catalogues DIFFER from {ref_name}: {', '.join(bad)}")


def kind(name: str) -> str:
    return "track" if name.startswith("track-") else name


def median(v: list[float]) -> float:
    return statistics.median(v) if v else float("nan")


def run_part(mode: str, args: argparse.Namespace, out: Path) -> dict:
    """One cold run of ``mode`` in a fresh process: wall, CPU of the whole process tree, loads, stage times."""
    shutil.rmtree(out, ignore_errors=True)
    from needle_id.pipeline.worker import WORKER_ENV

    env = dict(os.environ)
    if mode in ("plain", "sync", "w1t"):   # stage code in this process: a local worker's environment
        env.update(WORKER_ENV)
    load0 = os.getloadavg()[0]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    res = subprocess.run([sys.executable, __file__, "--part", mode, "--out", str(out), "--work", str(args.work),
                          "--n", str(args.n)], cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{mode} failed:\n{res.stderr[-3000:]}")
    d = json.loads(res.stdout.strip().splitlines()[-1])
    d.update(mode=mode, wall=wall, cpu=r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime,
             load=(load0, os.getloadavg()[0]))
    return d


def part_main(args: argparse.Namespace) -> None:
    t0 = time.time()
    datasets = make_datasets(args.work, args.n)
    pipe = args.work / "bench-pipeline.toml"
    if args.part == "plain":
        from needle_id.pipeline.worker import _warm_up, runtime_settings, worker_setup

        worker_setup(on_worker=True)             # what every Dask worker does (OpenCV threads, malloc)
        _warm_up()                               # and its warm-up task: the stage code's imports
        settings = [runtime_settings()]
        times = plain_loop(datasets, pipe, args.out)
        end = time.time()
    elif args.part == "sync":
        times, end, settings = sync_batch(datasets, pipe, args.out)
    else:
        times, end, settings = batch(datasets, pipe, args.out, int(args.part[1:2]),
                                     processes=not args.part.endswith("t"))
    print(json.dumps(dict(times=times, t0=t0, end=end, exit=time.time(), settings=settings)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "needle-id-bench-batch")
    ap.add_argument("--n", type=int, default=8, help="number of datasets (>= 4; default 8, was 4)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds of the modes")
    ap.add_argument("--modes", default="plain,sync,w1,w1t,w2",
                    help="comma-separated subset of plain,sync,w1,w1t,w2 (the targets need plain, w1, w2)")
    ap.add_argument("--demo", action="store_true", help="also the demo fit on 2 workers (slow)")
    ap.add_argument("--summary-from", type=Path, default=None, help="print the figures of a saved run")
    ap.add_argument("--demo-part", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--part", choices=("plain", "sync", "w1", "w1t", "w2"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.demo_part:
        print(json.dumps(demo_part(args.work)))
        return
    if args.part is not None:
        part_main(args)
        return
    if args.n < 4:
        ap.error("--n must be >= 4")
    print(f"needle-id batch benchmark in {args.work}: {args.n} datasets, {args.repeats} interleaved rounds; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    try:   # with autogroup, CPU is shared per session first: more workers get no more of a busy machine
        auto = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
        print(f"  scheduler autogroup {'on' if auto else 'off'}"
              + (": this run shares the CPU equally with every other busy session" if auto else ""))
    except OSError:
        pass
    all_modes = ["plain", "sync", "w1", "w1t", "w2"]
    modes = [m for m in all_modes if m in args.modes.split(",")]
    if not {"plain", "w1", "w2"} <= set(modes):
        ap.error("--modes must include plain, w1 and w2")
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    if args.summary_from is not None:        # print the figures of an earlier run again
        runs = json.loads(args.summary_from.read_text())
        modes = [m for m in all_modes if runs.get(m)]   # (a file of an older version may lack a mode)
        args.repeats = len(runs["plain"])
    else:
        make_datasets(args.work, args.n)
        (args.work / "bench-pipeline.toml").write_text(PIPELINE)
    for r in range(args.repeats if args.summary_from is None else 0):
        for m in modes[r % len(modes):] + modes[:r % len(modes)]:
            d = run_part(m, args, args.work / f"{m}-r{r}")
            runs[m].append(d)
            st = d["times"]
            print(f"  round {r + 1} {m:>5}: wall {d['wall']:6.1f} s, CPU of all processes {d['cpu']:6.1f} s "
                  f"({d['cpu'] / d['wall']:.2f} cores obtained), "
                  f"stages wall {sum(t[1] for t in st):6.1f} s / thread CPU {sum(t[2] for t in st):6.1f} s; "
                  f"load {d['load'][0]:.1f} -> {d['load'][1]:.1f}", flush=True)
    if args.summary_from is None:
        (args.work / "last-runs.json").write_text(json.dumps(runs))
        print(f"  (runs saved in {args.work / 'last-runs.json'}; --summary-from prints them again)")
    print("  runtime settings where the stages ran (needle_id.pipeline.worker.runtime_settings; "
          "'main_thread' is expected to differ):")
    ref = (runs["plain"][0].get("settings") or [{}])[0]
    for m in modes:
        for i, st in enumerate((runs[m][0].get("settings") or []) if runs[m] else []):
            diff = {k: v for k, v in st.items() if ref.get(k) != v}
            print(f"    {m:>5} #{i}: " + (", ".join(f"{k}={v}" for k, v in sorted(st.items())) if m == "plain"
                                       else ("same as plain" if not diff else
                                             "differs from plain: " + ", ".join(f"{k}={v}" for k, v in diff.items()))))
    wall = {m: median([d["wall"] for d in runs[m]]) for m in modes}
    cpu = {m: median([d["cpu"] for d in runs[m]]) for m in modes}
    paired_over = [a["wall"] / b["wall"] - 1 for a, b in zip(runs["w1"], runs["plain"])]
    paired_speed = [a["wall"] / b["wall"] for a, b in zip(runs["w1"], runs["w2"])]
    print(f"\nmedians over {args.repeats} rounds ({args.n} datasets, cold):")
    label = {"plain": "plain sequential loop, no Dask:",
             "sync": "run_batch(workers=1) = needle-id batch --workers 1 (Dask synchronous scheduler, in-process):",
             "w1": "run_batch, LocalCluster 1 worker:", "w1t": "run_batch, 1 worker thread (processes=False):",
             "w2": "run_batch, LocalCluster 2 workers:"}
    for m in modes:
        print(f"  {label[m]} wall {wall[m]:7.1f} s   CPU {cpu[m]:7.1f} s")
    print("  cores obtained (CPU / wall, median): " + ", ".join(
        f"{m} {median([d['cpu'] / d['wall'] for d in runs[m]]):.2f}" for m in modes))
    print(f"  speed-up 1 -> 2 workers (target >= 1.7x): {wall['w1'] / wall['w2']:.2f}x "
          f"(per round: {', '.join(f'{x:.2f}' for x in paired_speed)}); "
          f"CPU of 2 workers / 1 worker {cpu['w2'] / cpu['w1']:.2f}")
    print(f"  Dask overhead, 1 worker vs plain loop (target <= 10 %): {100 * (wall['w1'] / wall['plain'] - 1):+.1f} % "
          f"(per round: {', '.join(f'{100 * x:+.0f}' for x in paired_over)} %); "
          f"in CPU time {100 * (cpu['w1'] / cpu['plain'] - 1):+.1f} %")
    for m, what in (("sync", "Dask's synchronous scheduler (--workers 1)"),
                    ("w1t", "the same with the worker a thread of the client process")):
        if m in modes:
            paired = [a["wall"] / b["wall"] - 1 for a, b in zip(runs[m], runs["plain"])]
            print(f"  {what} vs plain loop: {100 * (wall[m] / wall['plain'] - 1):+.1f} % "
                  f"(per round: {', '.join(f'{100 * x:+.0f}' for x in paired)} %); "
                  f"in CPU time {100 * (cpu[m] / cpu['plain'] - 1):+.1f} %")
    print("  where the wall time goes (median s; from the start of the run's Python code, after the interpreter's"
          " start-up): before the first stage | first stage start to last stage end | after it, to the result"
          " (reports, catalogue) | cluster close and exit")
    for m in modes:
        ph = [(min(t[3] for t in d["times"]) - d["t0"], max(t[3] + t[1] for t in d["times"]) - min(t[3] for t in d["times"]),
               d["end"] - max(t[3] + t[1] for t in d["times"]), d["exit"] - d["end"]) for d in runs[m]]
        print(f"    {m:>5}: " + " | ".join(f"{median([p[i] for p in ph]):6.2f}" for i in range(4)))
    for m in [m for m in ("w1", "w1t", "w2") if m in modes]:
        conc = []
        for d in runs[m]:
            st = d["times"]
            span = max(t[3] + t[1] for t in st) - min(t[3] for t in st)
            conc.append(sum(t[1] for t in st) / span)
        print(f"  {m}: stages running at once (sum of stage walls / first start to last end): "
              f"{', '.join(f'{c:.2f}' for c in conc)}")
    print("  CPU outside the stage threads (all processes minus the stages' own thread CPU, median): " + ", ".join(
        f"{m} {median([d['cpu'] - sum(t[2] for t in d['times']) for d in runs[m]]):.1f} s" for m in modes))
    if args.summary_from is None:
        print(f"  results: {same_catalogues(args.work, modes, args.repeats)}")
    print(f"  load average now {os.getloadavg()[0]:.1f}")
    print("\nper stage kind, median over datasets, insertions and rounds: wall s | thread CPU s")
    head = {"plain": "plain", "sync": "sync", "w1": "1 worker", "w1t": "1 w. thread", "w2": "2 workers"}
    print(f"  {'stage':>11}  " + "  ".join(f"{head[m]:>13}" for m in modes) + "  CPU w1/plain  CPU w2/w1")
    kinds = sorted({kind(t[0]) for t in runs["plain"][0]["times"]})
    for k in kinds:
        cells, c = [], {}
        for m in modes:
            ts = [t for d in runs[m] for t in d["times"] if kind(t[0]) == k]
            c[m] = median([t[2] for t in ts])
            cells.append(f"{median([t[1] for t in ts]):5.2f} | {c[m]:5.2f}")
        print(f"  {k:>11}  " + "  ".join(f"{x:>13}" for x in cells) + f"  {c['w1'] / c['plain']:12.2f}"
              f"  {c['w2'] / c['w1']:9.2f}")
    if args.demo:
        res = subprocess.run([sys.executable, __file__, "--demo-part", "--work", str(args.work)], cwd=ROOT,
                             capture_output=True, text=True, check=True)
        d = json.loads(res.stdout.strip().splitlines()[-1])
        print(f"\nneedle-id fit datasets/demo-gelatin, 2 workers: cold {d['cold_s']:.1f} s "
              f"(tracking stages sum {d['track_stage_s_sum']:.1f} s), cached rerun {d['cached_s']:.2f} s "
              f"({d['n_cached']} stages reused, cluster started: {d['cached_started_cluster']})")
        print(f"  peak RSS: client {d['client_peak_rss_mb']:.0f} MB, workers "
              f"{', '.join(f'{x:.0f}' for x in d['worker_peak_rss_mb'])} MB")
        print("  demo stage times: " + ", ".join(f"{k} {v:.1f}" for k, v in d["stage_s"].items()
                                                 if not k.startswith("track-")))


if __name__ == "__main__":
    main()
