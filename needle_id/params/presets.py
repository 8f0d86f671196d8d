"""Named parameter sets from the literature, each citing its source.

The paper is M. Khadem, C. Rossa, R. S. Sloboda, N. Usmani, M. Tavakoli,
"A Two-body Rigid/Flexible Model of Needle Steering Dynamics in Soft Tissue",
IEEE/ASME Transactions on Mechatronics, 2016 (Tables I and II).

Two known problems of the printed tables are handled here (see
``docs/model.md`` and ``../shared/MODEL-NOTES.md`` points 8 and 9):

* Table II's A and I do not follow from its radii.  The presets keep the printed
  values only for comparison (a :class:`~needle_id.errors.PresetWarning` is
  issued); the model always uses the radius-derived A and I.
* Table I's K_I0 gives cutting forces of about 1e5 N.  The presets ``gelatin``,
  ``plastisol`` and ``beef`` therefore use a needle-id cutting scale that gives
  sub-newton forces (**not from the paper**); the as-printed values are available
  as ``gelatin-table1`` etc., and the simulator refuses them with a clear error.

Friction: the paper gives no LuGre parameters.  The friction values below are
needle-id's order-of-magnitude choice (about 0.1-0.3 N over a 100 mm insertion,
as reported for gels), clearly not from the paper.
"""

from __future__ import annotations

import warnings

from ..errors import ParameterError
from .needle import NeedleParams
from .rig import CarrierParams, TemplateParams
from .tissue import LuGreParams, TissueParams

__all__ = [
    "PAPER",
    "needle_preset",
    "tissue_preset",
    "template_preset",
    "carrier_preset",
    "needle_preset_names",
    "tissue_preset_names",
]

PAPER = ("Khadem et al., 'A Two-body Rigid/Flexible Model of Needle Steering Dynamics "
         "in Soft Tissue', IEEE/ASME Trans. Mechatronics 2016")

_NEEDLES: dict[str, dict] = {
    "brachytherapy-18G": dict(
        youngs_modulus_Pa=200e9, length_m=0.2, density_kg_m3=8030.0,
        outer_radius_m=0.63e-3, inner_radius_m=0.5e-3, bevel_angle_deg=20.0,
        printed_area_m2=4.81e-7, printed_second_moment_m4=7.75e-14,
        source=f"{PAPER}, Table II (brachytherapy needle)",
        notes=("Table II prints A = 4.81e-7 m^2 and I = 7.75e-14 m^4; the radii give "
               "4.615e-7 m^2 and 7.464e-14 m^4, which the model uses (MODEL-NOTES 9). "
               "Cutting width w_c = outer diameter (paper, after eq. 22)."),
    ),
    "nitinol-wire": dict(
        youngs_modulus_Pa=75e9, length_m=0.18, density_kg_m3=6500.0,
        outer_radius_m=0.5e-3, inner_radius_m=0.0, bevel_angle_deg=20.0,
        printed_area_m2=7.85e-7, printed_second_moment_m4=1.962e-13,
        source=f"{PAPER}, Table II (Nitinol wire)",
        notes=("Table II prints I = 1.962e-13 m^4, which is pi r^4; pi r^4 / 4 = "
               "4.909e-14 m^4 is used. The text says 18 mm long, Table II 0.18 m; "
               "0.18 m (the insertion depth is 120 mm) is used (MODEL-NOTES 9)."),
    ),
}

_SCALE_NOTE = ("K_I0 is needle-id's cutting scale, NOT from the paper: Table I prints "
               "{printed:g} Pa sqrt(m), which gives cutting forces of order 1e5 N "
               "(MODEL-NOTES 8). {why}")

_FRICTION = {
    "gelatin": LuGreParams(coulomb_N_m=1.5, static_N_m=2.0, stribeck_velocity_m_s=2e-3,
                           viscous_Ns_m2=30.0, bristle_stiffness_N_m2=2e4,
                           bristle_damping_Ns_m2=50.0),
    "plastisol": LuGreParams(coulomb_N_m=2.0, static_N_m=2.6, stribeck_velocity_m_s=2e-3,
                             viscous_Ns_m2=40.0, bristle_stiffness_N_m2=2e4,
                             bristle_damping_Ns_m2=50.0),
    "beef": LuGreParams(coulomb_N_m=2.5, static_N_m=3.5, stribeck_velocity_m_s=3e-3,
                        viscous_Ns_m2=25.0, bristle_stiffness_N_m2=2e4,
                        bristle_damping_Ns_m2=50.0),
}
_FRICTION_NOTE = " LuGre friction values are needle-id's order-of-magnitude choice, not from the paper."

_TABLE1 = {
    # name: (V_l, K_I0 printed, m, E [Pa], K_s, C_s)
    "gelatin": (0.145, 2.707e6, 1.117, 59.9e3, 1.583e5, 8.569e3),
    "plastisol": (0.177, 7.620e5, 0.851, 25.6e3, 0.598e5, 8.010e4),
    "beef": (0.280, 1.134e6, 0.838, 24.5e3, 3.202e5, 9.618e4),
}
_SCALE = {
    "gelatin": (2707.0, "2707 = printed / 1000, as in the MODEL-NOTES reference cases "
                        "(F_c = 0.123 N at 5 mm/s)."),
    "plastisol": (1524.0, "1524 as in the MODEL-NOTES reference cases (F_c = 0.096 N at 5 mm/s)."),
    "beef": (1134.0, "1134 = printed / 1000 (F_c about 0.05 N at 5 mm/s)."),
}
_POISSON = 0.49


def _tissue_kwargs(name: str, as_printed: bool) -> dict:
    vl, k_printed, m, e, ks, cs = _TABLE1[name]
    if as_printed:
        k = k_printed
        notes = ("As printed in Table I. K_I0 gives cutting forces of order 1e5 N "
                 "(MODEL-NOTES 8); the simulator refuses it unless explicitly allowed.")
    else:
        k, why = _SCALE[name]
        notes = _SCALE_NOTE.format(printed=k_printed, why=why)
    return dict(
        name=name + ("-table1" if as_printed else ""),
        stiffness_Ks_N_m2=ks, damping_Cs_Ns_m2=cs, youngs_modulus_Pa=e,
        poisson_ratio=_POISSON, limiting_crack_speed_m_s=vl, K_I0_Pa_sqrt_m=k,
        crack_exponent_m=m, friction=_FRICTION[name],
        source=f"{PAPER}, Table I ({name}); nu = {_POISSON} assumed (not printed)",
        notes=notes + _FRICTION_NOTE,
    )


def needle_preset_names() -> tuple[str, ...]:
    """Names accepted by :func:`needle_preset`."""
    return tuple(_NEEDLES)


def tissue_preset_names() -> tuple[str, ...]:
    """Names accepted by :func:`tissue_preset`."""
    return tuple(_TABLE1) + tuple(f"{n}-table1" for n in _TABLE1)


def needle_preset(name: str) -> NeedleParams:
    """Return the named needle from Table II of the paper.

    Issues a :class:`~needle_id.errors.PresetWarning` describing the printed
    inconsistencies of A and I.
    """
    try:
        kw = _NEEDLES[name]
    except KeyError:
        raise ParameterError(
            f"unknown needle preset {name!r}; choose one of {', '.join(_NEEDLES)}") from None
    return NeedleParams(name=name, **kw)


def tissue_preset(name: str) -> TissueParams:
    """Return the named tissue from Table I (with needle-id's cutting scale).

    ``"<tissue>-table1"`` returns the values exactly as printed, with a
    :class:`~needle_id.errors.PresetWarning`.
    """
    as_printed = name.endswith("-table1")
    base = name[: -len("-table1")] if as_printed else name
    if base not in _TABLE1:
        raise ParameterError(
            f"unknown tissue preset {name!r}; choose one of {', '.join(tissue_preset_names())}")
    params = TissueParams(**_tissue_kwargs(base, as_printed))
    if as_printed:
        from ..errors import PresetWarning

        warnings.warn(f"tissue preset '{name}': {params.notes}", PresetWarning, stacklevel=2)
    return params


def template_preset() -> TemplateParams:
    """The 18G grid template of Table II (K_t = 10e7 N/m, l_t = 20 mm, d_t = 5 mm)."""
    return TemplateParams(stiffness_N_m=10e7, length_m=0.02, distance_m=0.005,
                          source=f"{PAPER}, Table II (grid template)")


def carrier_preset() -> CarrierParams:
    """The carrier of Table II (m_c = 0.045 kg)."""
    return CarrierParams(mass_kg=0.045, source=f"{PAPER}, Table II (carrier)")
