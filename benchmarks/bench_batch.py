"""Batch processing on Dask: 1 vs 2 workers, Dask overhead, and the demo fit on 2 workers.

Usage (from the repository root; takes ~10-15 min on a 2-core machine)::

    nice -n 10 python benchmarks/bench_batch.py [--work /tmp/needle-id-bench-batch] [--n 4]

1. Makes ``--n`` small virtual-rig datasets (once; kept in ``--work``) with
   ``needle-id dataset synth`` from ``datasets/truth/demo-gelatin.toml`` with a
   reduced protocol (4 insertions of 60 mm, 4 cutting runs, 2 relaxations, a 60 s
   friction sweep) and seeds 1..n, and a light pipeline (1 start, no profile intervals).
2. Fits them all, cold, three ways: a plain sequential loop over the stages (no
   Dask: the runner's own stage functions called one after the other, in a fresh
   process with a Dask worker's thread limits), ``needle-id batch`` on a 1-worker
   LocalCluster, and on a 2-worker one.  The sum of the stage functions' own
   times is printed beside each wall time (wall minus it = scheduling overhead).
   Prints wall times, the speed-up 1 -> 2 workers (target >= 1.7x) and the Dask
   overhead on 1 worker against the plain loop (target <= 10 %).
3. In a fresh process: ``needle-id fit datasets/demo-gelatin`` cold and cached on
   2 workers, with the peak RSS of the client and of each worker.

Times are wall-clock on a shared machine: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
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


def plain_loop(datasets: list[Path], pipeline: Path, out: Path) -> float:
    """Every stage of every dataset, one after the other, no Dask (the pre-Dask runner)."""
    from needle_id.data import open_dataset
    from needle_id.pipeline.batch import _finish, _input_hash
    from needle_id.pipeline.catalogue import write_records
    from needle_id.pipeline.config import load_pipeline
    from needle_id.pipeline.runner import _order, execute_stage, stage_key_of
    from needle_id.pipeline.stages import build_stages

    t = time.perf_counter()
    cfg = load_pipeline(pipeline)
    for d in datasets:
        ds = open_dataset(d)
        o = (out / ds.name).resolve()
        stages = build_stages(ds, cfg, o)
        keys, outcomes = {}, {}
        for st in _order(stages):
            keys[st.name] = stage_key_of(st, keys)[0]
            outcomes[st.name] = execute_stage(st, keys[st.name], o / "stages" / st.name, outcomes)
            assert outcomes[st.name].status == "done", outcomes[st.name].message
        res = _finish(ds, cfg, o, _input_hash(ds, stages), None, outcomes)
        write_records(out / "catalogue.sqlite", res["rows"])
    return time.perf_counter() - t


def batch(datasets: list[Path], pipeline: Path, out: Path, workers: int) -> float:
    from needle_id.pipeline.batch import run_batch
    from needle_id.pipeline.executor import DaskExecutor

    t = time.perf_counter()
    with DaskExecutor(workers=workers, dashboard=False) as ex:
        run = run_batch(datasets, pipeline, out, executor=ex, progress=False)
    secs = time.perf_counter() - t
    assert run.ok, [d.errors for d in run.datasets]
    return secs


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


def stage_sum(out: Path) -> float:
    """Sum of the stage functions' own times in an output root (compute, without scheduling)."""
    return sum(json.loads(f.read_text())["seconds"] for f in out.glob("*/stages/*/stage.json"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "needle-id-bench-batch")
    ap.add_argument("--n", type=int, default=4, help="number of datasets (>= 4)")
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--demo-part", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--plain-part", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.demo_part:
        print(json.dumps(demo_part(args.work)))
        return
    if args.plain_part is not None:
        import cv2

        cv2.setNumThreads(1)                     # as in a Dask worker (needle_id.pipeline.executor)
        datasets = make_datasets(args.work, args.n)
        print(json.dumps(dict(seconds=plain_loop(datasets, args.work / "bench-pipeline.toml", args.plain_part))))
        return
    print(f"needle-id batch benchmark in {args.work}; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    datasets = make_datasets(args.work, args.n)
    pipe = args.work / "bench-pipeline.toml"
    pipe.write_text(PIPELINE)
    for sub in ("w1", "w2"):
        shutil.rmtree(args.work / sub, ignore_errors=True)
    # The plain loop runs in a fresh process with the thread limits a Dask worker has
    # (OMP/MKL/OpenBLAS 1 thread, set by distributed's nanny), so the comparison is of
    # the scheduling, not of BLAS threads competing for the two cores.
    shutil.rmtree(args.work / "plain1", ignore_errors=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    res = subprocess.run([sys.executable, __file__, "--plain-part", str(args.work / "plain1"), "--work",
                          str(args.work), "--n", str(args.n)], cwd=ROOT, env=env, capture_output=True,
                         text=True, check=True)
    t_plain = json.loads(res.stdout.strip().splitlines()[-1])["seconds"]
    print(f"plain sequential loop (no Dask), {args.n} datasets: {t_plain:7.1f} s  "
          f"(stages {stage_sum(args.work / 'plain1'):.1f} s)", flush=True)
    t1 = batch(datasets, pipe, args.work / "w1", 1)
    print(f"needle-id batch, LocalCluster 1 worker:     {t1:7.1f} s  (stages {stage_sum(args.work / 'w1'):.1f} s; "
          f"Dask overhead {100 * (t1 / t_plain - 1):+.1f} %, target <= 10 %)", flush=True)
    t2 = batch(datasets, pipe, args.work / "w2", 2)
    print(f"needle-id batch, LocalCluster 2 workers:    {t2:7.1f} s  (stages {stage_sum(args.work / 'w2'):.1f} s; "
          f"speed-up {t1 / t2:.2f}x over 1 worker, target >= 1.7x)", flush=True)
    print(f"load average now {os.getloadavg()[0]:.1f}")
    stages = {}
    for f in (args.work / "w2").glob("*/stages/*/stage.json"):
        name = f.parent.name
        kind = "track" if name.startswith("track-") else name
        stages.setdefault(kind, []).append(json.loads(f.read_text())["seconds"])
    print("stage times on 2 workers, per stage (median over datasets and insertions):")
    for k, v in sorted(stages.items()):
        v = sorted(v)
        print(f"  {k:>11}: {v[len(v) // 2]:6.2f} s  (n={len(v)})")
    if not args.skip_demo:
        res = subprocess.run([sys.executable, __file__, "--demo-part", "--work", str(args.work)], cwd=ROOT,
                             capture_output=True, text=True, check=True)
        d = json.loads(res.stdout.strip().splitlines()[-1])
        print(f"needle-id fit datasets/demo-gelatin, 2 workers: cold {d['cold_s']:.1f} s "
              f"(tracking stages sum {d['track_stage_s_sum']:.1f} s), cached rerun {d['cached_s']:.2f} s "
              f"({d['n_cached']} stages reused, cluster started: {d['cached_started_cluster']})")
        print(f"  peak RSS: client {d['client_peak_rss_mb']:.0f} MB, workers "
              f"{', '.join(f'{x:.0f}' for x in d['worker_peak_rss_mb'])} MB")
        print("  demo stage times: " + ", ".join(f"{k} {v:.1f}" for k, v in d["stage_s"].items()
                                                 if not k.startswith("track-")))


if __name__ == "__main__":
    main()
