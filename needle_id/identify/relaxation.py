"""Relaxation (indentation) tests: Kelvin-Voigt vs standard linear solid, start values for K_s, C_s.

Models, fitted with lmfit on the whole ramp + hold record (``x`` the indenter
position after contact, clipped at 0; ``F_0`` a force offset):

* Kelvin-Voigt (the paper): ``F = F_0 + k x + c dx/dt`` with ``dx/dt`` from a
  Savitzky-Golay filter. It cannot relax during the hold (MODEL-NOTES 11).
* Standard linear solid / Prony series (``n_terms`` Maxwell arms):
  ``F = F_0 + k_inf x + sum_i k_i h_i``, ``h_i = int exp(-(t - s)/tau_i) dx(s)``,
  integrated exactly for piecewise-linear ``x`` (a first-order recursive filter).

With a flat cylindrical indenter of radius ``a`` (Sneddon),
``F = 2 a E / (1 - nu^2) x``, so every stiffness ``k`` maps to a modulus
``E = k (1 - nu^2) / (2 a)`` and a damping ``c`` to a viscosity
``eta = c (1 - nu^2) / (2 a)``.

Start values for the final needle-steering fit (:func:`start_values_for_tissue`)
------------------------------------------------------------------------------
**No longer used to start or bound the final fit** (issue 9): on a phantom whose
K_s/E differs from the preset's the truth can lie outside these bounds. The
final fit starts from a scan of the deflection data
(:mod:`needle_id.identify.starts`); this rule is kept in ``tissue_start.toml``
and in the report for comparison.

The paper's Table I relates the tissue's per-length Kelvin-Voigt stiffness K_s
to its indentation modulus E: K_s/E = 2.643 (gelatin), 2.336 (plastisol),
13.07 (beef) [N/m^2 per Pa]. The rule is:

1. ``E_kv`` = mean of the Kelvin-Voigt moduli of the relaxation fits (or the
   given ``youngs_modulus_Pa`` when no indenter radius is known);
   ``tau_kv`` = mean retardation time ``c/k`` of the Kelvin-Voigt fits.
2. ``K_s`` start = ``r E_kv`` with ``r`` the Table I ratio of the named tissue
   (``gelatin``, ``plastisol``, ``beef``), otherwise the geometric mean 4.33 of
   the three; bounds ``[r_min/2, 2 r_max] E_kv`` = ``[1.17, 26.1] E_kv``.
3. ``C_s`` start = ``K_s start x tau_kv`` (the same retardation time);
   bounds ``[K_s lower x tau_kv / 10, K_s upper x tau_kv x 10]``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lmfit
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter

from ..errors import ParameterError
from ..params import tissue_preset
from ..io import provenance, write_json
from ..io.toml import write_toml
from ._fitresult import (
    FitResult,
    ParameterEstimate,
    _check_series,
    _savgol,
    _uniform_dt,
    correlation_from_covariance,
)

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes

__all__ = [
    "TABLE1_KS_OVER_E",
    "RelaxationFit",
    "fit_relaxation",
    "start_values_for_tissue",
    "write_tissue_start_file",
]

#: K_s / E of the paper's Table I [N/m^2 per Pa].
TABLE1_KS_OVER_E = {name: tissue_preset(name).stiffness_Ks_N_m2 / tissue_preset(name).youngs_modulus_Pa
                    for name in ("gelatin", "plastisol", "beef")}


@dataclass(frozen=True, eq=False, kw_only=True)
class RelaxationFit(FitResult):
    """Kelvin-Voigt fit (the base fields) and the standard-linear-solid fit of one test.

    ``rmse_ratio`` is RMSE(KV) / RMSE(SLS): how much worse Kelvin-Voigt is.
    ``modulus_Pa`` / ``viscosity_Pa_s`` are the Sneddon conversions (None without radius).
    """

    sls: FitResult
    rmse_ratio: float
    stiffness_N_m: float
    damping_Ns_m: float
    modulus_Pa: float | None
    viscosity_Pa_s: float | None
    indenter_radius_m: float | None
    poisson_ratio: float
    time_s: NDArray = field(repr=False)
    force_N: NDArray = field(repr=False)
    kv_force_N: NDArray = field(repr=False)
    sls_force_N: NDArray = field(repr=False)

    @property
    def retardation_time_s(self) -> float:
        """Kelvin-Voigt retardation time c/k [s]."""
        return self.damping_Ns_m / self.stiffness_N_m

    def plot(self, ax: Axes | None = None) -> Axes:
        """Measured force with the Kelvin-Voigt and SLS fits against time."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(7, 4))
        ax.plot(self.time_s, self.force_N, ".", ms=1, color="0.6", label="measured")
        ax.plot(self.time_s, self.kv_force_N, "-", label=f"Kelvin-Voigt (RMSE {self.rmse:.3g} N)")
        ax.plot(self.time_s, self.sls_force_N, "--", label=f"{self.sls.model} (RMSE {self.sls.rmse:.3g} N)")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("force [N]")
        ax.set_title("relaxation test")
        ax.legend()
        ax.grid(alpha=0.3)
        return ax


def _estimates(r: lmfit.minimizer.MinimizerResult, units: dict[str, str]) -> tuple[ParameterEstimate, ...]:
    out = []
    for name, unit in units.items():
        p = r.params[name]
        se = float(p.stderr) if p.stderr is not None and np.isfinite(p.stderr) else None
        ok = se is not None and se <= abs(p.value)
        out.append(ParameterEstimate(name, float(p.value), se, unit, identifiable=ok,
                                     note="" if ok else "poorly identified (relative stderr > 100 % or none)"))
    return tuple(out)


def fit_relaxation(time_s: ArrayLike, indenter_position_m: ArrayLike, force_N: ArrayLike, *,
                   indenter_radius_m: float | None = None, poisson_ratio: float = 0.49,
                   n_terms: int | str = 1, velocity_window_s: float = 0.02) -> RelaxationFit:
    """Fit Kelvin-Voigt and a standard linear solid (Prony, ``n_terms`` arms) to ramp + hold.

    Parameters
    ----------
    time_s, indenter_position_m, force_N : array_like
        Uniformly sampled record; position 0 at contact, positive into the tissue.
    indenter_radius_m : float, optional
        Radius of a flat cylindrical indenter: converts stiffnesses to moduli (Sneddon).
    poisson_ratio : float
        nu for the Sneddon conversion (0.49, the project's assumption).
    n_terms : int or "auto"
        Maxwell arms of the SLS/Prony model (1 = standard linear solid, 2-3 = Prony).
        ``"auto"``: 1, 2 and 3 arms are fitted and the one with the smallest BIC
        whose ``k_inf`` has a standard error is kept. A hold that is short
        against the slowest relaxation biases ``k_inf`` of too few arms upwards
        (a 30 s hold of the virtual rig's 0.8/6/30 s Prony tissue: +8 % with 1
        arm, ~+1 % with 3), so the long-time modulus needs ``"auto"``.
    velocity_window_s : float
        Savitzky-Golay window of the indenter velocity.

    Returns
    -------
    RelaxationFit

    Raises
    ------
    ParameterError
        Bad series, non-uniform sampling, no indentation, bad radius or n_terms.
    """
    what = "fit_relaxation"
    t, x, F = _check_series(what, 100, time_s=time_s, indenter_position_m=indenter_position_m,
                            force_N=force_N)
    if indenter_radius_m is not None and not indenter_radius_m > 0:
        raise ParameterError(f"{what}: indenter_radius_m = {indenter_radius_m!r} must be > 0")
    if not 0 <= poisson_ratio < 0.5 or n_terms not in (1, 2, 3, "auto"):
        raise ParameterError(f"{what}: poisson_ratio in [0, 0.5) and n_terms in 1..3 or 'auto' required")
    dt = _uniform_dt(what, t)
    xc = np.clip(x, 0.0, None)
    depth = float(xc.max())
    if depth <= 0:
        raise ParameterError(f"{what}: the indenter never enters the tissue (max position {x.max():.3g} m)")
    i_peak = int(np.argmax(xc >= 0.98 * depth))
    if t[-1] - t[i_peak] < 10 * dt or i_peak < 3:
        raise ParameterError(f"{what}: the record needs a ramp and a hold phase")
    v = _savgol(xc, dt, velocity_window_s, 1)
    f_end, f_peak = float(np.median(F[-max(5, t.size // 50):])), float(F[: i_peak + t.size // 20].max())
    pre = xc <= 0
    f0 = float(np.median(F[pre])) if pre.sum() >= 5 else 0.0

    # (a) Kelvin-Voigt
    pk = lmfit.Parameters()
    pk.add("offset_N", value=f0)
    pk.add("stiffness_N_m", value=max((f_end - f0) / depth, 1e-9), min=0.0)
    pk.add("damping_Ns_m", value=0.0, min=0.0)

    def kv(p: lmfit.Parameters) -> NDArray:
        return p["offset_N"].value + p["stiffness_N_m"].value * xc + p["damping_Ns_m"].value * v

    rk = lmfit.minimize(lambda p: kv(p) - F, pk, method="leastsq")

    # (b) SLS / Prony
    dx = np.diff(xc, prepend=xc[0])
    t_ramp = max(float(t[i_peak] - t[np.argmax(xc > 0)]), dt)
    t_hold = float(t[-1] - t[i_peak])

    def fit_sls(n: int):
        ps = lmfit.Parameters()
        ps.add("offset_N", value=f0)
        ps.add("k_inf_N_m", value=max((f_end - f0) / depth, 1e-9), min=0.0)
        for i in range(n):
            ps.add(f"k{i + 1}_N_m", value=max((f_peak - f_end) / depth, 1e-9) / n, min=0.0)
            tau0 = math.sqrt(t_ramp * t_hold) * 10.0 ** (i - (n - 1) / 2)
            ps.add(f"tau{i + 1}_s", value=tau0, min=dt / 2, max=50 * (t[-1] - t[0]))

        def sls(p: lmfit.Parameters) -> NDArray:
            f = p["offset_N"].value + p["k_inf_N_m"].value * xc
            for i in range(1, n + 1):
                tau = p[f"tau{i}_s"].value
                a = math.exp(-dt / tau)
                h = lfilter([tau * (1 - a) / dt], [1.0, -a], dx)
                f = f + p[f"k{i}_N_m"].value * h
            return f

        return lmfit.minimize(lambda p: sls(p) - F, ps, method="leastsq"), sls

    if n_terms == "auto":
        cands = []
        for n in (1, 2, 3):
            r_n, f_n = fit_sls(n)
            se = r_n.params["k_inf_N_m"].stderr
            if n == 1 or (se is not None and np.isfinite(se)):
                cands.append((float(r_n.bic), n, r_n, f_n))
        _, n_terms, rs, sls = min(cands, key=lambda c: c[0])
    else:
        rs, sls = fit_sls(int(n_terms))
    rmse_k = float(np.sqrt(np.mean(rk.residual**2)))
    rmse_s = float(np.sqrt(np.mean(rs.residual**2)))
    k, c = rk.params["stiffness_N_m"].value, rk.params["damping_Ns_m"].value
    conv = None if indenter_radius_m is None else (1 - poisson_ratio**2) / (2 * indenter_radius_m)
    kv_units = {"offset_N": "N", "stiffness_N_m": "N/m", "damping_Ns_m": "N s/m"}
    kv_params = list(_estimates(rk, kv_units))
    notes = [(f"ramp + hold to {1e3 * depth:.3g} mm; Kelvin-Voigt RMSE {rmse_k:.3g} N vs "
             f"{n_terms}-arm SLS/Prony {rmse_s:.3g} N (ratio {rmse_k / max(rmse_s, 1e-300):.3g})")]
    if conv is not None:
        for src, name, unit in (("stiffness_N_m", "youngs_modulus_Pa", "Pa"),
                                ("damping_Ns_m", "viscosity_Pa_s", "Pa s")):
            p = next(q for q in kv_params if q.name == src)
            kv_params.append(ParameterEstimate(
                name, p.value * conv, None if p.stderr is None else p.stderr * conv, unit,
                identifiable=p.identifiable, vary=False,
                note=f"Sneddon, flat punch a = {1e3 * indenter_radius_m:.3g} mm, nu = {poisson_ratio:g}"))
    sls_units = {"offset_N": "N", "k_inf_N_m": "N/m"}
    for i in range(1, n_terms + 1):
        sls_units.update({f"k{i}_N_m": "N/m", f"tau{i}_s": "s"})
    sls_fit = FitResult(model="standard linear solid" if n_terms == 1 else f"{n_terms}-term Prony",
                        parameters=_estimates(rs, sls_units), correlation_names=tuple(rs.var_names),
                        correlation=correlation_from_covariance(rs.covar, len(rs.var_names)),
                        rmse=rmse_s, rmse_unit="N", n_points=int(t.size), success=bool(rs.success),
                        message=str(rs.message))
    return RelaxationFit(
        model="Kelvin-Voigt", parameters=tuple(kv_params), correlation_names=tuple(rk.var_names),
        correlation=correlation_from_covariance(rk.covar, len(rk.var_names)), rmse=rmse_k,
        rmse_unit="N", n_points=int(t.size), success=bool(rk.success), message=str(rk.message),
        notes=tuple(notes), sls=sls_fit, rmse_ratio=rmse_k / max(rmse_s, 1e-300),
        stiffness_N_m=float(k), damping_Ns_m=float(c),
        modulus_Pa=None if conv is None else float(k * conv),
        viscosity_Pa_s=None if conv is None else float(c * conv),
        indenter_radius_m=indenter_radius_m, poisson_ratio=poisson_ratio,
        time_s=t, force_N=F, kv_force_N=kv(rk.params), sls_force_N=sls(rs.params))


def start_values_for_tissue(relaxation_fits: Sequence[RelaxationFit], *, tissue: str | None = None,
                            youngs_modulus_Pa: float | None = None) -> dict[str, Any]:
    """Start values and bounds of K_s and C_s by the rule of the module docstring.

    Parameters
    ----------
    relaxation_fits : sequence of RelaxationFit
        Kelvin-Voigt fits of the relaxation tests (e.g. depths 5, 8, 10 mm).
    tissue : str, optional
        ``gelatin``, ``plastisol`` or ``beef`` selects that Table I ratio.
    youngs_modulus_Pa : float, optional
        E to use when the fits carry no modulus (no indenter radius).

    Returns
    -------
    dict
        ``{"K_s_N_m2": {value, min, max, unit}, "C_s_Ns_m2": {...}, "rule": str, "inputs": {...}}``.
    """
    if len(relaxation_fits) == 0:
        raise ParameterError("start_values_for_tissue: no relaxation fits given")
    moduli = [f.modulus_Pa for f in relaxation_fits if f.modulus_Pa is not None]
    if moduli:
        e_kv, e_src = float(np.mean(moduli)), "mean Kelvin-Voigt modulus (Sneddon) of the relaxation fits"
    elif youngs_modulus_Pa is not None and youngs_modulus_Pa > 0:
        e_kv, e_src = float(youngs_modulus_Pa), "given Young's modulus (no indenter radius)"
    else:
        raise ParameterError("start_values_for_tissue: the fits have no modulus (indenter radius "
                             "unknown); pass youngs_modulus_Pa")
    tau = float(np.mean([f.retardation_time_s for f in relaxation_fits]))
    ratios = TABLE1_KS_OVER_E
    key = (tissue or "").lower()
    r = ratios.get(key, float(np.exp(np.mean(np.log(list(ratios.values()))))))
    lo_r, hi_r = 0.5 * min(ratios.values()), 2.0 * max(ratios.values())
    ks, ks_lo, ks_hi = r * e_kv, lo_r * e_kv, hi_r * e_kv
    cs, cs_lo, cs_hi = ks * tau, ks_lo * tau / 10.0, ks_hi * tau * 10.0
    return {
        "K_s_N_m2": {"value": ks, "min": ks_lo, "max": ks_hi, "unit": "N/m^2"},
        "C_s_Ns_m2": {"value": cs, "min": cs_lo, "max": cs_hi, "unit": "N s/m^2"},
        "rule": ("K_s = r E_kv, r = Table I K_s/E of the tissue (geometric mean 4.33 if unknown), bounds "
              "[0.5 min r, 2 max r] E_kv; C_s = K_s tau_kv, bounds [K_s,min tau/10, K_s,max tau 10] "
              "(needle_id.identify.relaxation docstring)"),
        "inputs": {"E_kv_Pa": e_kv, "E_source": e_src, "tau_kv_s": tau, "ratio_Ks_over_E": r,
                    "ratio_source": f"Table I {key}" if key in ratios else "geometric mean of Table I",
                    "n_fits": len(relaxation_fits),
                    "kv_rmse_N": [f.rmse for f in relaxation_fits],
                    "sls_rmse_N": [f.sls.rmse for f in relaxation_fits]}}


def _no_none(v: Any) -> Any:
    """TOML has no null: ``None`` is written as the string ``"none"``."""
    if isinstance(v, dict):
        return {k: _no_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_no_none(x) for x in v]
    return "none" if v is None else v


def write_tissue_start_file(path: str | os.PathLike, start_values: dict[str, Any], *,
                            inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """Write the start values for the final fit as JSON (``.json``) or TOML (``.toml``).

    The file holds ``K_s_N_m2`` and ``C_s_Ns_m2`` (value, min, max, unit), the rule,
    its inputs and a provenance record (package version, input file hashes).
    """
    path = Path(path)
    doc = dict(schema="needle-id tissue start values v1", **start_values,
               provenance=provenance([Path(p) for p in inputs]))
    if path.suffix == ".toml":
        write_toml(path, _no_none(doc))
    elif path.suffix == ".json":
        write_json(path, doc)
    else:
        raise ParameterError(f"{path}: use a .json or .toml file name")
    return path
