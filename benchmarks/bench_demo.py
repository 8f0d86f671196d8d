"""Benchmark of the whole cold ``needle-id fit datasets/demo-gelatin`` and its cached rerun (issue 12).

Runs the command line in a subprocess (``python -m needle_id.cli fit ...`` from
the repository root, so this checkout's code) into a temporary output folder,
twice: cold, then again on the cached stages.  Prints the wall time of each,
the stage functions' own times (tracking sum, final fit, validation), the cold
run's timeline (when each stage ran: what lies on the critical path), and the
peak memory:

* ``tree peak RSS``: the largest sum of the resident set sizes of the CLI
  process and all its descendants (Dask workers included when ``--workers`` is
  given), sampled every 0.1 s with psutil (a short spike between samples can be
  missed);
* ``largest single process``: ``getrusage(RUSAGE_CHILDREN).ru_maxrss``, the
  peak of the biggest waited-for descendant (exact, from the kernel).

Targets: cold <= 40 s, rerun <= 5 s on this 2-core machine.  Times are
wall-clock on a possibly shared machine: say how loaded it was.  Last line:
``demo_cold_s=<number> demo_rerun_s=<number> demo_peak_rss_mb=<number>``.

``--baseline REF [--repeats N]`` instead times the package of git ``REF`` (exported
with ``git archive``, this checkout's numba cache reused) and this checkout
alternately, cold and rerun each, and prints the medians and the cold ratio: a
before/after of one run on a noisy machine.

Run: ``nice -n 10 python benchmarks/bench_demo.py [--workers N] [--keep DIR]``
or ``... --workers 2 --baseline main [--repeats 3]``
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
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "datasets" / "demo-gelatin"


class TreeRSS:
    """Peak summed RSS of a process and its descendants, sampled in a thread."""

    def __init__(self, pid: int, interval_s: float = 0.1) -> None:
        self.proc, self.interval = psutil.Process(pid), interval_s
        self.peak_bytes, self.peak_processes = 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                procs = [self.proc] + self.proc.children(recursive=True)
            except psutil.Error:
                break
            total = 0
            for p in procs:
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            if total > self.peak_bytes:
                self.peak_bytes, self.peak_processes = total, len(procs)
            self._stop.wait(self.interval)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def run_cli(out: Path, workers: int | None, root: Path = ROOT) -> tuple[float, TreeRSS, str]:
    """``needle-id fit`` of the demo with the code of the checkout ``root``: wall, memory, output."""
    cmd = [sys.executable, "-m", "needle_id.cli", "fit", str(DEMO), "--out", str(out), "--quiet"]
    if workers:
        cmd += ["--workers", str(workers)]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    mon = TreeRSS(p.pid)
    text, _ = p.communicate()
    wall = time.perf_counter() - t0
    mon.stop()
    if p.returncode != 0:
        raise SystemExit(f"needle-id fit failed ({p.returncode}):\n{text[-3000:]}")
    return wall, mon, text


def stage_seconds(out: Path) -> dict[str, float]:
    """Own time of every stage of the run in ``out`` (from its stage.json)."""
    secs = {}
    for f in out.rglob("stages/*/stage.json"):
        try:
            secs[f.parent.name] = float(json.loads(f.read_text())["seconds"])
        except (KeyError, ValueError, json.JSONDecodeError):
            pass
    return secs


def timeline(out: Path, t_start: float) -> list[tuple[float, float, str]]:
    """``(start, end, stage)`` of every stage of the run in ``out``, seconds after ``t_start``.

    The end is the modification time of the stage's ``stage.json`` (written when the
    stage function returned), the start that minus the stage's own time.
    """
    rows = []
    for f in out.rglob("stages/*/stage.json"):
        try:
            secs = float(json.loads(f.read_text())["seconds"])
        except (KeyError, ValueError, json.JSONDecodeError):
            continue
        end = f.stat().st_mtime - t_start
        rows.append((end - secs, end, f.parent.name))
    return sorted(rows)


def print_timeline(rows: list[tuple[float, float, str]], wall: float) -> None:
    """Where the cold run's wall time went: before the first stage, the phases, after the last."""
    if not rows:
        return
    track = [r for r in rows if r[2].startswith("track-")]
    other = [r for r in rows if not r[2].startswith("track-")]
    for a, b, n in other:
        print(f"  {n:<14s} {a:6.1f} -> {b:6.1f} s ({b - a:5.1f} s)")
    if track:
        print(f"  {'tracking':<14s} {min(r[0] for r in track):6.1f} -> {max(r[1] for r in track):6.1f} s "
              f"({len(track)} stages, {sum(r[1] - r[0] for r in track):.1f} s of stage time)")
    first = min(r[0] for r in rows if r[2] != "dataset-check") if len(rows) > 1 else rows[0][0]
    print(f"  before the first pipeline stage: {first:.1f} s (CLI start, dataset check, workers); "
          f"after the last: {wall - max(r[1] for r in rows):.1f} s (report, cluster close)")
    busy = stages_running(rows)
    if busy:
        span = sum(busy.values())
        print("  from the first pipeline stage to the last: " + ", ".join(
            f"{n} stage(s) running {t:.1f} s" for n, t in sorted(busy.items())) + f" (of {span:.1f} s)")


def stages_running(rows: list[tuple[float, float, str]]) -> dict[int, float]:
    """Seconds during which 0, 1, 2, ... pipeline stages ran at once (dataset check left out)."""
    rows = [r for r in rows if r[2] != "dataset-check"]
    if not rows:
        return {}
    events = sorted([(a, 1) for a, _, _ in rows] + [(b, -1) for _, b, _ in rows])
    out: dict[int, float] = {}
    n, t_prev = 0, events[0][0]
    for t, step in events:
        out[n] = out.get(n, 0.0) + (t - t_prev)
        n, t_prev = n + step, t
    out.pop(0, None) if out.get(0, 0.0) < 1e-9 else None
    return out


def export_baseline(ref: str, dest: Path) -> Path:
    """The package of git ``ref`` in ``dest`` (``git archive``), with this checkout's numba cache
    for every kernel module whose source is the same (so the baseline compiles nothing)."""
    dest.mkdir(parents=True, exist_ok=True)
    tar = subprocess.run(["git", "archive", ref, "needle_id"], cwd=ROOT, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    for cached in (ROOT / "needle_id").rglob("__pycache__/*.nb[ic]"):
        module = cached.name.split(".")[0] + ".py"
        src, old = cached.parent.parent / module, dest / cached.parent.parent.relative_to(ROOT) / module
        if src.is_file() and old.is_file() and src.read_bytes() == old.read_bytes():
            (old.parent / "__pycache__").mkdir(exist_ok=True)
            shutil.copy2(cached, old.parent / "__pycache__" / cached.name)
            st = src.stat()
            os.utime(old, ns=(st.st_atime_ns, st.st_mtime_ns))  # numba keys its cache on the source stamp
    return dest


def compare(ref: str, workers: int | None, repeats: int) -> None:
    """Cold run and rerun of ``ref`` and of this checkout, alternated ``repeats`` times: medians."""
    with tempfile.TemporaryDirectory() as tmp:
        roots = {ref: export_baseline(ref, Path(tmp) / "baseline"), "this checkout": ROOT}
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in roots}
        for i in range(repeats):
            for label, root in roots.items():
                out = Path(tmp) / f"out-{i}-{len(times[label])}-{abs(hash(label))}"
                t_start = time.time()
                cold, mon, _ = run_cli(out, workers, root)
                rows = timeline(out, t_start)
                secs = stage_seconds(out)
                rerun, _, _ = run_cli(out, workers, root)
                times[label].append((cold, rerun))
                print(f"  run {i + 1}, {label}: cold {cold:.1f} s, rerun {rerun:.1f} s "
                      f"(load {os.getloadavg()[0]:.1f}); peak RSS of the tree {mon.peak_bytes / 2**20:.0f} MB; "
                      f"stage own times: tracking {sum(v for k, v in secs.items() if k.startswith('track')):.1f} s, "
                      f"final fit {secs.get('final-fit', float('nan')):.1f} s, "
                      f"validation {secs.get('validation', float('nan')):.1f} s", flush=True)
                print_timeline(rows, cold)
    med = {k: (statistics.median(c for c, _ in v), statistics.median(r for _, r in v)) for k, v in times.items()}
    (b_cold, b_re), (n_cold, n_re) = med[ref], med["this checkout"]
    print(f"medians of {repeats} alternated run(s): {ref} cold {b_cold:.1f} s / rerun {b_re:.1f} s; "
          f"this checkout cold {n_cold:.1f} s / rerun {n_re:.1f} s; cold ratio {n_cold / b_cold:.2f}")
    print(f"demo_cold_s={n_cold:.2f} demo_cold_baseline_s={b_cold:.2f} demo_cold_ratio={n_cold / b_cold:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=None, help="pass --workers N to needle-id fit")
    ap.add_argument("--keep", type=Path, default=None, help="output folder to keep (default: a temporary one)")
    ap.add_argument("--baseline", default=None, metavar="REF",
                    help="also time git REF (e.g. main): old and new alternated, medians and their ratio")
    ap.add_argument("--repeats", type=int, default=1, help="alternated runs of each with --baseline")
    args = ap.parse_args()
    if args.baseline:
        print(f"load average before: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
        compare(args.baseline, args.workers, args.repeats)
        return
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        raise SystemExit(f"--keep {args.keep}: the folder must be new or empty (a cold run)")
    print(f"load average before: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "demo"
        t_start = time.time()
        cold, mon, _ = run_cli(out, args.workers)
        secs = stage_seconds(out)
        rows = timeline(out, t_start)
        rerun, mon2, text = run_cli(out, args.workers)
    track = sum(v for k, v in secs.items() if k.startswith("track"))
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    tree_mb = mon.peak_bytes / 2**20
    print(f"cold needle-id fit datasets/demo-gelatin: {cold:.1f} s wall "
          f"(workers: {args.workers or 'default'}); cached rerun {rerun:.1f} s")
    print(f"stage own times: tracking {track:.1f} s over {sum(k.startswith('track') for k in secs)} stages, "
          f"final fit {secs.get('final-fit', float('nan')):.1f} s, "
          f"validation {secs.get('validation', float('nan')):.1f} s, "
          f"all stages {sum(secs.values()):.1f} s")
    print("cold run timeline (seconds after the CLI started):")
    print_timeline(rows, cold)
    print(f"peak RSS cold: process tree {tree_mb:.0f} MB ({mon.peak_processes} processes at the peak, "
          f"sampled), largest single process {child_mb:.0f} MB; rerun tree {mon2.peak_bytes / 2**20:.0f} MB")
    print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"demo_cold_s={cold:.2f} demo_rerun_s={rerun:.2f} demo_peak_rss_mb={tree_mb:.0f}")


if __name__ == "__main__":
    main()
