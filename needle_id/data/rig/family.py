"""A seeded family of virtual-rig phantoms for the recovery benchmark, and a small protocol.

Ranges (log-uniform unless noted), relative to the demo gelatin phantom
(K_s 1.583e5 N/m^2, C_s 8569 N s/m^2, E 59.9 kPa, V_l 0.145 m/s, m 1.117,
K_I0 6000 Pa sqrt(m), LuGre Coulomb 1.5 N/m, viscous 30 N s/m^2):

=========  ==================  ===================================================
parameter  range               basis
=========  ==================  ===================================================
K_s        0.3-5 x  (4.7e4-7.9e5 N/m^2)   Khadem et al. 2016 Table I spans 0.6e5
           (plastisol) to 3.2e5 (beef); widened both ways
C_s        0.2-10 x (1.7e3-8.6e4 N s/m^2) Table I spans 8.6e3 (gelatin) to
           9.6e4 (beef)
E          0.3-4 x  (18-240 kPa)          gelatin and agar 10-100 kPa (Hall et al.
           1997, IEEE UFFC 44:1355), PVA cryogel ~20-600 kPa (Fromageau et al.
           2007, IEEE UFFC 54:498), plastisol 25.6 kPa, beef 24.5 kPa (Table I),
           platinum-cure silicones (Ecoflex-class) ~50-100 kPa
V_l        0.08-0.5 m/s                   Table I: 0.145-0.280 m/s
m          0.6-1.6 (uniform)              Table I: 0.838-1.117
K_I0       0.5-2 x (3-12 kPa sqrt(m))     needle-id cutting scale (MODEL-NOTES), as
           the printed Table I values give ~1e5 N
friction   0.5-3 x Coulomb/static, 0.33-3 x viscous: needle-id order of magnitude
           (0.1-1 N over a 100 mm insertion, as reported for gels and ex-vivo
           tissue, e.g. Okamura et al. 2004 IEEE TBME 51:1707)
=========  ==================  ===================================================

Draws whose cutting force at the slowest insertion falls outside the
simulator's plausible range are redrawn (seeded), so every phantom is simulable.

:func:`small_protocol` is a reduced paper protocol (one synth + fit well under a
minute without the camera): friction 60 s, cutting at 7 velocities 5-60 mm/s,
beyond the fastest insertion as the design advice asks (3 trials; with 4
velocities to 50 mm/s and 2 trials the cutting uncertainty dominated K_s,
see docs/identification.md), 2 relaxation depths, insertions to 100 mm at
10/20/50 mm/s (calibration, 3 repeats) and 30 mm/s and 5 mm/s with a rotation at
50 mm (held out, 2 repeats).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np

from ...params import tissue_preset

__all__ = ["DEMO", "RANGES", "small_protocol", "phantom_family"]

#: Demo gelatin values the ranges are relative to.
_GEL = tissue_preset("gelatin")      # Table I gelatin (the demo's tissue preset)
DEMO = dict(stiffness_Ks_N_m2=_GEL.stiffness_Ks_N_m2, damping_Cs_Ns_m2=_GEL.damping_Cs_Ns_m2,
            youngs_modulus_Pa=_GEL.youngs_modulus_Pa, limiting_crack_speed_m_s=_GEL.limiting_crack_speed_m_s,
            crack_exponent_m=_GEL.crack_exponent_m, K_I0_Pa_sqrt_m=6000.0,   # demo truth file's cutting scale
            coulomb_N_m=1.5, viscous_Ns_m2=30.0)

#: (low, high, "log" | "lin") in absolute units.
RANGES: dict[str, tuple[float, float, str]] = {
    "stiffness_Ks_N_m2": (0.3 * DEMO["stiffness_Ks_N_m2"], 5.0 * DEMO["stiffness_Ks_N_m2"], "log"),
    "damping_Cs_Ns_m2": (0.2 * DEMO["damping_Cs_Ns_m2"], 10.0 * DEMO["damping_Cs_Ns_m2"], "log"),
    "youngs_modulus_Pa": (0.3 * DEMO["youngs_modulus_Pa"], 4.0 * DEMO["youngs_modulus_Pa"], "log"),
    "limiting_crack_speed_m_s": (0.08, 0.5, "log"),
    "crack_exponent_m": (0.6, 1.6, "lin"),
    "K_I0_Pa_sqrt_m": (3000.0, 12000.0, "log"),
    "coulomb_N_m": (0.75, 4.5, "log"),
    "viscous_Ns_m2": (10.0, 90.0, "log"),
}


def small_protocol(cutting_velocities_mm_s: tuple[float, ...] = (5.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0), *,
                   insertions: bool = True, calibration: bool = True) -> dict[str, Any]:
    """The ``[protocol]`` table of the reduced protocol (module docstring)."""
    runs = [dict(velocity_mm_s=10.0, repeats=3), dict(velocity_mm_s=20.0, repeats=3),
            dict(velocity_mm_s=50.0, repeats=3), dict(velocity_mm_s=30.0, repeats=2),
            dict(velocity_mm_s=5.0, rotations_mm=[50.0], repeats=2)]
    return dict(insertion_depth_mm=100.0, pre_s=0.4, post_s=0.3, calibration=calibration,
                friction=dict(trials=1, duration_s=60.0, amplitude_mm=10.0, mean_depth_mm=50.0),
                cutting=dict(velocities_mm_s=list(cutting_velocities_mm_s), trials=3, depth_mm=30.0),
                relaxation=dict(depths_mm=[5.0, 10.0], hold_s=30.0),
                insertions=runs if insertions else [])


def _draw(rng: np.random.Generator, lo: float, hi: float, kind: str) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))) if kind == "log" else rng.uniform(lo, hi))


def _cutting_force_N(t: dict[str, float], v: float = 0.005) -> float:
    """Axial cutting force of the 18G needle at ``v`` (for the plausibility redraw)."""
    from ...identify.cutting import axial_cutting_force_N
    from ...params import needle_preset

    nd = needle_preset("brachytherapy-18G")
    return float(axial_cutting_force_N(v, t["K_I0_Pa_sqrt_m"], t["limiting_crack_speed_m_s"],
                                       t["crack_exponent_m"], youngs_modulus_Pa=t["youngs_modulus_Pa"],
                                       poisson_ratio=0.49, cutting_width_m=nd.effective_cutting_width_m,
                                       bevel_angle_deg=nd.bevel_angle_deg))


def phantom_family(n: int = 12, seed: int = 2026, *, protocol: dict[str, Any] | None = None,
                   force_range_N: tuple[float, float] = (0.05, 1.0)) -> list[dict[str, Any]]:
    """``n`` truth dictionaries (for :func:`~needle_id.data.rig.truth_from_dict`), seeded.

    Every draw is redrawn until the axial cutting force at 5 mm/s lies in
    ``force_range_N`` and V_l exceeds the fastest insertion or cutting velocity by 20 %.
    """
    rng = np.random.default_rng(seed)
    proto = protocol or small_protocol()
    vmax = 1e-3 * max([r["velocity_mm_s"] for r in proto["insertions"]] + list(proto["cutting"]["velocities_mm_s"]))
    out = []
    while len(out) < n:
        t = {k: _draw(rng, *r) for k, r in RANGES.items()}
        if t["limiting_crack_speed_m_s"] < 1.2 * vmax:
            continue
        f = _cutting_force_N(t)
        if not force_range_N[0] <= f <= force_range_N[1]:
            continue
        k = len(out) + 1
        fr = dict(coulomb_N_m=t["coulomb_N_m"], static_N_m=1.33 * t["coulomb_N_m"], viscous_Ns_m2=t["viscous_Ns_m2"])
        tissue = {kk: t[kk] for kk in ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2", "youngs_modulus_Pa",
                                       "limiting_crack_speed_m_s", "crack_exponent_m", "K_I0_Pa_sqrt_m")}
        out.append(dict(name=f"family-{k:02d}", description=f"recovery-benchmark phantom {k} (seed {seed})",
                        tissue=dict(preset="gelatin", **tissue, friction=fr),
                        phantom=dict(tissue=f"family-{k:02d}"),
                        protocol=copy.deepcopy(proto)))
    return out
