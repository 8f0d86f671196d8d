"""Force-side diagnosis of the liver recordings (needle_id.identify.liver.force_diagnosis).

A synthetic trial with known extensions always runs; the real-data test reads
``liver-axial-force`` of the real recordings (found by ``tests/_real.py``) and is
skipped when it is absent.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from needle_id.identify.liver.force_diagnosis import (FORCE_DIAGNOSIS_COLUMNS, diagnose_trial_forces,
                                                      force_diagnosis_markdown)
from needle_id.identify.liver.trial import _fit_hold

from _real import REAL


LIVER = REAL / "liver-axial-force"


def _synthetic(k: float, f0: float, tau: float, seed: int = 0) -> dict:
    """Traces of a trial whose insertion rises by k N/m, retraction has intercept f0, hold relaxes with tau."""
    rng = np.random.default_rng(seed)
    q, fc = 10.0, 0.8
    ti = np.arange(0.0, 16.0, 1e-3)
    Li = 5e-3 * ti
    fcut = fc + k * Li + rng.normal(0, 0.01, ti.size)
    mask = np.ones(ti.size, bool)
    tr = np.arange(0.0, 16.0, 1e-3)
    Lr = 0.08 - 5e-3 * tr
    fr = -(f0 + q * Lr) + rng.normal(0, 0.01, tr.size)
    tb = np.arange(0.0, 55.0, 0.05)
    fb = 0.4 + 1.2 * np.exp(-tb / tau) + rng.normal(0, 0.003, tb.size)
    m = {n: _fit_hold(tb, fb, [], e)[1] for n, e in (("kv", 0), ("sls", 1), ("p2", 2))}
    ph = SimpleNamespace(retraction=SimpleNamespace(slice=slice(0, tr.size)))
    return {"ins": (ti, Li, fcut, mask, mask), "t": tr, "L": Lr, "f": fr, "phases": ph,
            "keep_ret": (tr[500], tr[-500]), "hold": (tb, fb, m["kv"], m["sls"], m["p2"], [])}


def test_synthetic_trial_recovers_the_extensions_it_was_made_with():
    d = diagnose_trial_forces(_synthetic(k=4.0, f0=0.3, tau=4.0))
    assert set(FORCE_DIAGNOSIS_COLUMNS) <= set(d)
    assert d["diag_ins_rising_k_N_m"] == pytest.approx(4.0, rel=0.03)
    assert d["diag_ins_dbic"] < -10 and d["diag_ins_rising_ho_N"] < 0.3 * d["diag_ins_base_ho_N"]
    assert d["diag_ret_dbic"] < -10 and d["diag_ret_intercept_ho_N"] < 0.3 * d["diag_ret_base_ho_N"]
    assert d["diag_hold_sls_rmse_N"] < 0.2 * d["diag_hold_kv_rmse_N"]
    assert d["diag_hold_sls_tau_first_half_s"] == pytest.approx(4.0, rel=0.05)
    assert d["diag_hold_sls_ho_N"] < 0.5 * d["diag_hold_kv_ho_N"]
    # and without the extensions, none of them is needed
    z = diagnose_trial_forces(_synthetic(k=0.0, f0=0.0, tau=4.0, seed=1))
    assert abs(z["diag_ins_rising_k_N_m"]) < 0.3 and z["diag_ins_dbic"] > -10
    assert z["diag_ret_dbic"] > -10
    assert z["diag_ins_base_rmse_N"] < 3 * z["diag_floor_ins_N"] + 1e-3


@pytest.mark.realdata
def test_real_liver_force_diagnosis():
    root = LIVER
    if not (root / "Data0").is_dir():
        pytest.skip(f"real liver dataset not found at {root} (see ../shared/real/README.md)")
    from needle_id.data.adapters.liver import open_liver_dataset
    from needle_id.identify.liver.trial import analyse_liver_trial

    ds = open_liver_dataset(root)
    rows = []
    for tr in ds.trials("sampled"):
        if tr.name not in ("Data0", "Data8", "Data21", "Data30"):
            continue
        row, _, traces = analyse_liver_trial(tr, keep_traces=True)
        row.update(diagnose_trial_forces(traces))
        rows.append(row)
    assert len(rows) == 4
    df = pd.DataFrame(rows)
    for c in FORCE_DIAGNOSIS_COLUMNS:
        assert df[c].map(lambda v: math.isfinite(v)).all(), c
    # nested least-squares forms: an extension never fits worse in-sample
    assert (df.diag_ins_rising_rmse_N <= df.diag_ins_base_rmse_N + 1e-12).all()
    assert (df.diag_ret_intercept_rmse_N <= df.diag_ret_base_rmse_N + 1e-12).all()
    # what the current analysis sees: depth-rising force of a few N/m, a positive intercept
    # f_0 (the -0.3 N of -F at L = 0), SLS far better than Kelvin-Voigt in every hold
    assert 0.0 < df.diag_ins_rising_k_N_m.median() < 15.0
    assert (df.diag_ret_dbic < -10).all() and (df.friction_offset_N > 0).all()
    assert (df.diag_hold_sls_rmse_N < 0.8 * df.diag_hold_kv_rmse_N).all()
    text = "\n".join(force_diagnosis_markdown(df.assign(status="ok")))
    assert "Force-side diagnosis" in text and "cannot decide" in text and "/4 trials" in text
