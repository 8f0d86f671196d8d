"""Recovery on phantoms other than the demo (issue 9); see benchmarks/recovery.py for the family."""

from __future__ import annotations

import math

import pytest

from needle_id.data.rig.family import RANGES, phantom_family, small_protocol
from needle_id.data.rig.truth import truth_from_dict


def test_family_is_seeded_inside_the_documented_ranges_and_valid():
    a, b = phantom_family(12, seed=5), phantom_family(12, seed=5)
    assert a == b and len({f["name"] for f in a}) == 12
    assert a != phantom_family(12, seed=6)
    for f in a:
        t = f["tissue"]
        for k in ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2", "youngs_modulus_Pa", "limiting_crack_speed_m_s",
                  "crack_exponent_m", "K_I0_Pa_sqrt_m"):
            lo, hi, _ = RANGES[k]
            assert lo <= t[k] <= hi
        assert t["limiting_crack_speed_m_s"] >= 1.2 * 0.06
        truth = truth_from_dict(f)                      # the rig accepts every draw
        assert truth.tissue_params().stiffness_Ks_N_m2 == t["stiffness_Ks_N_m2"]
    # the family spans most of each range (12 draws)
    ks = sorted(f["tissue"]["stiffness_Ks_N_m2"] for f in a)
    assert math.log(ks[-1] / ks[0]) > 0.5 * math.log(RANGES["stiffness_Ks_N_m2"][1] / RANGES["stiffness_Ks_N_m2"][0])
    p = small_protocol()
    assert max(p["cutting"]["velocities_mm_s"]) >= max(r["velocity_mm_s"] for r in p["insertions"])


def _check(r):
    p = {q["parameter"]: q for q in r["parameters"]}
    ref = r["reference"]
    for n in ("K_s", "C_s"):
        q = p[n]
        assert q["ci95"][0] <= q["truth"] <= q["ci95"][1], q          # the 95 % interval covers the truth
    ks, cs = p["K_s"], p["C_s"]
    assert ks["identifiable"]
    # the chain (cutting, friction, relaxation upstream) adds little to the sampling error of the
    # trials, which the reference fit (upstream at truth, the same 8 modes, the same measured
    # insertion forces) shows
    assert ks["value"] == pytest.approx(ref["K_s_forces"], rel=0.05)
    assert ks["value"] == pytest.approx(ks["truth"], rel=0.10)
    if cs["identifiable"]:
        assert cs["value"] == pytest.approx(ref["C_s_forces"], rel=0.12)
        assert cs["value"] == pytest.approx(cs["truth"], rel=0.15)
    # each calibration condition's cutting force, measured from its insertions' base Fx, is within
    # 2 % of the mean of the rig's per-trial truth (the trials' K_I0 scatter by 2 %, F_c by 4 %)
    forced = r["calibration_cutting_force_N"]
    assert set(forced) == set(ref["forces_true"])
    for name, f_true in ref["forces_true"].items():
        assert forced[name] == pytest.approx(f_true, rel=0.02), name
    # the stage acceleration was found in the robot logs (the rig's 1 m/s^2)
    fast = [a for n, a in r["acceleration_m_s2"].items() if not n.startswith("v05")]
    assert all(a == pytest.approx(1.0, rel=0.06) for a in fast)
    # E from the BIC-chosen Prony fits (30 s holds): no longer biased ~+8 %
    e = p["E"]
    assert e["value"] == pytest.approx(e["truth"], rel=0.03) and e["ci95"][0] <= e["truth"] <= e["ci95"][1]
    # a parameter reported identifiable is never far off
    for q in r["parameters"]:
        if q["identifiable"] and q["value"] is not None:
            assert abs(q["value"] / q["truth"] - 1) < 0.25, q


@pytest.mark.slow
@pytest.mark.parametrize("k", [0, 2])
def test_recovery_of_family_phantoms(k, tmp_path):
    """family-01 (soft, damped) and family-03; ~60 s each plus ~20 s for the reference fit (no camera)."""
    from needle_id.identify.recovery import recover_phantom

    r = recover_phantom(phantom_family(12)[k], seed=1000 + k, workdir=tmp_path, reference=True)  # as the benchmark
    _check(r)
