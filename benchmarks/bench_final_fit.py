"""Benchmark of the final fit on the bundled demo dataset (issue 6).

Runs the upstream stages once (cached in a temporary folder), then times the
final-fit stage alone (K_s, C_s through the simulator, multi-start, profile
intervals, convergence guard) and prints its wall time and number of simulator
calls. Last line: ``final_fit_s=<number>``. Target: under 60 s on this machine.

Run: ``python benchmarks/bench_final_fit.py``
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from needle_id.data import open_dataset
from needle_id.pipeline import run_stages
from needle_id.pipeline.config import load_pipeline
from needle_id.pipeline.stages import build_stages

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo-gelatin"


def main() -> None:
    ds, cfg = open_dataset(DEMO), load_pipeline()
    with tempfile.TemporaryDirectory() as tmp:
        stages = build_stages(ds, cfg, Path(tmp))
        upstream = [s for s in stages if s.name not in ("final-fit", "validation")]
        t0 = time.perf_counter()
        run_stages(upstream, tmp)
        t_up = time.perf_counter() - t0
        fit_stage = [s for s in stages if s.name == "final-fit"]
        t0 = time.perf_counter()
        out = run_stages(upstream + fit_stage, tmp)["final-fit"]
        wall = time.perf_counter() - t0
    if out.status != "done":
        raise SystemExit(f"final fit failed: {out.message}")
    fit = out.result["fit"]
    print(f"upstream stages (friction, relaxation, cutting, camera, {len(upstream) - 4} tracking): {t_up:.1f} s")
    print(f"final fit: {wall:.1f} s wall ({fit['fit_time_s']:.1f} s in the optimiser), "
          f"{fit['n_calls']} simulator calls, n = {cfg.n_modes} modes, {cfg.n_starts} starts, "
          f"profile intervals {'on' if cfg.profile_intervals else 'off'}")
    print(f"K_s = {out.result['values']['stiffness_Ks_N_m2']:.5g} N/m^2, "
          f"C_s = {out.result['values']['damping_Cs_Ns_m2']:.5g} N s/m^2, RMSE {1e3 * fit['rmse_m']:.3f} mm")
    print(f"final_fit_s={wall:.2f}")


if __name__ == "__main__":
    main()
