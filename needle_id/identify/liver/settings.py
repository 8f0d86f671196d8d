"""Constants, the summarised quantities and the settings of the liver analysis."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from ...errors import ParameterError

__all__ = ["DEFAULT_OUT", "CUTTING_WIDTH_M", "TIP_ANGLE_DEG", "QUANTITIES", "PunctureDetector", "LiverSettings"]


DEFAULT_OUT = Path("reports/liver-axial-force")
"""Default result folder."""

#: 18G outer diameter used as the cutting width w_c [m] (project 18G preset).
CUTTING_WIDTH_M = 1.26e-3
#: Assumed tip angle alpha [deg] (project default bevel angle; not reported for the trocar).
TIP_ANGLE_DEG = 20.0

#: Quantities summarised across trials: column -> (unit, description).
QUANTITIES: dict[str, tuple[str, str]] = {
    "friction_N_per_m": ("N/m", "friction per unit inserted length q at 5 mm/s (retraction slope)"),
    "friction_offset_N": ("N", "intercept f_0 of the retraction line (-F = f_0 + q L)"),
    "friction_origin_N_per_m": ("N/m", "through-origin estimate median(-F/L), L >= 20 mm"),
    "friction_rmse_N": ("N", "RMSE of the retraction line"),
    "post_retraction_force_N": ("N", "force left after the retraction (needle out)"),
    "max_insertion_force_N": ("N", "maximum insertion force"),
    "cutting_baseline_N": ("N", "median insertion-minus-friction force between punctures"),
    "cutting_trend_N_per_m": ("N/m", "slope of insertion-minus-friction force vs depth"),
    "n_punctures": ("-", "punctures detected in the steady insertion"),
    "puncture_drop_median_N": ("N", "median drop size of the trial's punctures"),
    "puncture_depth_first_mm": ("mm", "depth of the first puncture"),
    "K_I0_over_sqrtE_sqrtN_m": ("sqrt(N/m)", ("apparent K_I0/sqrt(E') at 5 mm/s (V << V_l, "
                                "w_c 1.26 mm, alpha 20 deg)")),
    "cutting_energy_J_m2": ("J/m^2", "axial cutting energy per area F_cut / w_c"),
    "hold_start_force_N": ("N", "force at the start of the hold (SLS fit at t = 0)"),
    "sls_F_inf_N": ("N", "SLS relaxed force F_inf"),
    "sls_tau_s": ("s", "SLS relaxation time tau"),
    "relaxed_fraction": ("-", "A / (F_inf + A): fraction of the hold force that relaxes"),
    "kv_rmse_N": ("N", "Kelvin-Voigt RMSE over the hold"),
    "sls_rmse_N": ("N", "SLS RMSE over the hold"),
    "prony2_rmse_N": ("N", "2-term Prony RMSE over the hold"),
    "kv_over_sls_rmse": ("-", "RMSE(KV) / RMSE(SLS)"),
    "n_hold_steps": ("-", "sudden force steps found in the hold (fitted as steps)"),
}


@dataclass(frozen=True)
class PunctureDetector:
    """Settings of :func:`detect_punctures` (see the :mod:`needle_id.identify.liver` docstring).

    Parameters
    ----------
    min_drop_N : float
        Smallest force drop counted as a puncture [N].
    window_s : float
        The drop must happen within this time after the peak, and the peak must be
        the maximum over this time before it [s].
    smooth_s : float
        Running-median window [s].
    noise_factor : float
        The threshold is at least this many noise standard deviations.
    """

    min_drop_N: float = 0.05
    window_s: float = 0.2
    smooth_s: float = 0.015
    noise_factor: float = 5.0

    def __post_init__(self) -> None:
        for name in ("min_drop_N", "window_s", "smooth_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"PunctureDetector.{name} must be a finite number > 0, got {v!r}")
        if not self.noise_factor >= 0:
            raise ParameterError(f"PunctureDetector.noise_factor must be >= 0, got {self.noise_factor!r}")


@dataclass(frozen=True)
class LiverSettings:
    """Settings of the liver analysis (see the :mod:`needle_id.identify.liver` docstring)."""

    punctures: PunctureDetector = field(default_factory=PunctureDetector)
    steady_tolerance: float = 0.10
    retraction_skip_m: float = 5e-3
    origin_min_length_m: float = 20e-3
    pre_puncture_s: float = 0.5
    post_puncture_s: float = 0.1
    hold_bin_s: float = 0.05
    min_step_N: float = 0.05
    step_window_s: float = 0.1
    step_skip_s: float = 1.0
    cutting_width_m: float = CUTTING_WIDTH_M
    tip_angle_deg: float = TIP_ANGLE_DEG
