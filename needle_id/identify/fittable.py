"""The tissue fields a deflection fit may free (a module of its own so that reading a pipeline
file does not import the simulator through :mod:`needle_id.identify.problem`)."""

from __future__ import annotations

__all__ = ["FITTABLE_PARAMETERS"]

#: Tissue fields that may be free in a fit, with their short names and units.
FITTABLE_PARAMETERS: dict[str, tuple[str, str]] = {
    "stiffness_Ks_N_m2": ("K_s", "N/m^2"),
    "damping_Cs_Ns_m2": ("C_s", "N s/m^2"),
    "K_I0_Pa_sqrt_m": ("K_I0", "Pa sqrt(m)"),
}
