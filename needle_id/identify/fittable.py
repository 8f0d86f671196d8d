"""The choices of identification a pipeline file names: the tissue fields a deflection fit may
free and the cutting stage's friction removal (a module of its own so that reading a pipeline
file imports neither the simulator, through :mod:`needle_id.identify.problem`, nor lmfit)."""

from __future__ import annotations

__all__ = ["FITTABLE_PARAMETERS", "FRICTION_REMOVALS"]

#: Tissue fields that may be free in a fit, with their short names and units.
FITTABLE_PARAMETERS: dict[str, tuple[str, str]] = {
    "stiffness_Ks_N_m2": ("K_s", "N/m^2"),
    "damping_Cs_Ns_m2": ("C_s", "N s/m^2"),
    "K_I0_Pa_sqrt_m": ("K_I0", "Pa sqrt(m)"),
}

#: Ways the cutting stage removes friction from a trial's force (the first is the default):
#: ``"intercept"``, the intercept at zero inserted length of the trial's own force-length line;
#: ``"lugre"``, subtracting ``L q_ss(V)`` of the friction fit (:mod:`needle_id.identify.cutting`).
FRICTION_REMOVALS: tuple[str, ...] = ("intercept", "lugre")
