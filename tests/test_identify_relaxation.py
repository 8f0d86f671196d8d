"""Relaxation fits (Kelvin-Voigt vs SLS) and the K_s / C_s start-value rule."""

from __future__ import annotations

import json
import sys

import matplotlib
import numpy as np
import pytest
import tomllib
from scipy.ndimage import gaussian_filter1d
from scipy.signal import lfilter

from needle_id.errors import ParameterError
from needle_id.identify.relaxation import (
    TABLE1_KS_OVER_E,
    fit_relaxation,
    start_values_for_tissue,
    write_tissue_start_file,
)

matplotlib.use("Agg")

A = 5e-3                                         # flat punch radius [m]
K_KV = 2 * A * 59.9e3 / (1 - 0.49**2)            # Sneddon stiffness of gelatin, 788 N/m


def ramp(t: np.ndarray, depth: float = 5e-3, v: float = 0.01, t0: float = 0.5) -> np.ndarray:
    """10 mm/s ramp to ``depth`` with corners smoothed over ~50 ms."""
    x = np.clip((t - t0) * v, 0.0, depth)
    return gaussian_filter1d(x, 0.05 / (t[1] - t[0]) / 3)


def kv_record(seed: int, k: float = K_KV, c: float = 50.0, hold: float = 60.0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 1.0 + hold, 1e-3)
    x = ramp(t)
    f = 0.02 + k * x + c * np.gradient(x, t) + rng.normal(0.0, 0.01, t.size)
    return t, np.round(x / 1e-6) * 1e-6, f


def sls_record(seed: int, k_inf: float = 400.0, k1: float = 600.0, tau: float = 3.0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 61.0, 1e-3)
    x = ramp(t)
    a = np.exp(-1e-3 / tau)
    h = lfilter([tau * (1 - a) / 1e-3], [1.0, -a], np.diff(x, prepend=0.0))
    f = 0.02 + k_inf * x + k1 * h + rng.normal(0.0, 0.01, t.size)
    return t, np.round(x / 1e-6) * 1e-6, f


def test_kelvin_voigt_recovers_stiffness_and_modulus():
    fit = fit_relaxation(*kv_record(0), indenter_radius_m=A)
    assert fit.stiffness_N_m == pytest.approx(K_KV, rel=0.05)
    assert fit.damping_Ns_m == pytest.approx(50.0, rel=0.05)
    assert fit.modulus_Pa == pytest.approx(59.9e3, rel=0.05)
    assert fit["youngs_modulus_Pa"].unit == "Pa"
    assert fit.rmse == pytest.approx(0.01, rel=0.1)
    assert fit.rmse_ratio == pytest.approx(1.0, abs=0.05)   # SLS gains nothing on KV data
    json.dumps(fit.to_dict())
    assert fit.plot() is not None


def test_sls_fits_sls_data_much_better_than_kelvin_voigt():
    fit = fit_relaxation(*sls_record(1))
    assert fit.modulus_Pa is None
    assert fit.sls["tau1_s"].value == pytest.approx(3.0, rel=0.02)
    assert fit.sls["k_inf_N_m"].value == pytest.approx(400.0, rel=0.02)
    assert fit.sls.rmse == pytest.approx(0.01, rel=0.1)
    assert fit.rmse_ratio > 10.0
    prony = fit_relaxation(*sls_record(1), n_terms=2)
    assert prony.sls.rmse <= fit.sls.rmse * 1.001


def test_start_values_follow_the_documented_rule(tmp_path):
    fits = [fit_relaxation(*kv_record(s), indenter_radius_m=A) for s in (2, 3)]
    sv = start_values_for_tissue(fits, tissue="gelatin")
    e = np.mean([f.modulus_Pa for f in fits])
    tau = np.mean([f.damping_Ns_m / f.stiffness_N_m for f in fits])
    r = TABLE1_KS_OVER_E
    assert sv["K_s_N_m2"]["value"] == pytest.approx(r["gelatin"] * e)
    assert sv["K_s_N_m2"]["min"] == pytest.approx(0.5 * min(r.values()) * e)
    assert sv["K_s_N_m2"]["max"] == pytest.approx(2 * max(r.values()) * e)
    assert sv["C_s_Ns_m2"]["value"] == pytest.approx(r["gelatin"] * e * tau)
    assert sv["K_s_N_m2"]["min"] < 1.583e5 < sv["K_s_N_m2"]["max"]   # Table I gelatin K_s inside
    unknown = start_values_for_tissue(fits)
    assert unknown["inputs"]["ratio_Ks_over_E"] == pytest.approx(4.33, rel=0.01)
    for name in ("start.toml", "start.json"):
        path = write_tissue_start_file(tmp_path / name, sv)
        text = path.read_text()
        doc = tomllib.loads(text) if name.endswith("toml") else json.loads(text)
        assert doc["K_s_N_m2"]["value"] == pytest.approx(sv["K_s_N_m2"]["value"])
        assert doc["provenance"]["package"] == "needle-id"
    with pytest.raises(ParameterError, match="youngs_modulus_Pa"):
        start_values_for_tissue([fit_relaxation(*kv_record(4))])
    no_radius = start_values_for_tissue([fit_relaxation(*kv_record(4))], youngs_modulus_Pa=6e4)
    assert no_radius["K_s_N_m2"]["value"] == pytest.approx(4.33 * 6e4, rel=0.01)


@pytest.mark.parametrize("case", ["length", "nan", "short", "no-contact", "radius"])
def test_bad_inputs(case):
    t, x, f = kv_record(5, hold=2.0)
    kw = {}
    if case == "length":
        args, msg = (t, x[:-1], f), "same length"
    elif case == "nan":
        f[3] = np.inf
        args, msg = (t, x, f), "NaN"
    elif case == "short":
        args, msg = (t[:20], x[:20], f[:20]), "at least"
    elif case == "no-contact":
        args, msg = (t, -np.abs(x), f), "never enters"
    else:
        args, msg, kw = (t, x, f), "must be > 0", {"indenter_radius_m": -1.0}
    with pytest.raises(ParameterError, match=msg):
        fit_relaxation(*args, **kw)


@pytest.mark.slow
def test_kv_uncertainty_covers_truth_in_most_seeds():
    covered = sum(fit_relaxation(*kv_record(100 + s, hold=10.0))["stiffness_N_m"].covers(K_KV)
                  for s in range(10))
    print(f"Kelvin-Voigt stiffness 2-sigma coverage over 10 seeds: {covered}", file=sys.stderr)
    assert covered >= 7


def prony3_record(seed: int, hold: float = 30.0, k_inf: float = 400.0):
    """Three relaxation times (0.8, 6, 30 s, as the virtual rig) and a hold no longer than the slowest."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 1.0 + hold, 1e-3)
    x = ramp(t)
    f = 0.02 + k_inf * x
    for g, tau in ((0.9, 0.8), (0.5, 6.0), (0.25, 30.0)):
        a = np.exp(-1e-3 / tau)
        f = f + g * k_inf * lfilter([tau * (1 - a) / 1e-3], [1.0, -a], np.diff(x, prepend=0.0))
    return t, np.round(x / 1e-6) * 1e-6, f + rng.normal(0.0, 0.01, t.size)


def test_auto_prony_removes_the_short_hold_bias_of_one_arm():
    one = fit_relaxation(*prony3_record(4))
    auto = fit_relaxation(*prony3_record(4), n_terms="auto")
    k1 = one.sls["k_inf_N_m"].value
    ka, se = auto.sls["k_inf_N_m"].value, auto.sls["k_inf_N_m"].stderr
    assert k1 > 1.04 * 400.0                       # one arm cannot relax the 30 s term: biased high
    assert auto.sls.model in ("2-term Prony", "3-term Prony")
    assert ka == pytest.approx(400.0, rel=0.03)
    assert se is not None and abs(ka - 400.0) < 4 * se + 0.005 * 400.0
    assert auto.sls.rmse <= one.sls.rmse
    # on single-arm data "auto" keeps (or matches) the standard linear solid
    sls = fit_relaxation(*sls_record(2), n_terms="auto")
    assert sls.sls["k_inf_N_m"].value == pytest.approx(400.0, rel=0.02)
    with pytest.raises(ParameterError, match="auto"):
        fit_relaxation(*sls_record(2), n_terms=4)
