"""Tissue parameter sets: Kelvin-Voigt tissue, fracture cutting model, LuGre friction."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import ParameterError
from ._validate import require_nonnegative, require_positive, require_range

__all__ = ["LuGreParams", "TissueParams"]


@dataclass(frozen=True)
class LuGreParams:
    """LuGre friction parameters *per unit inserted length* of needle.

    The friction force on the inserted part of the needle is
    ``F_f = L_in * (sigma0 z + sigma1 dz/dt + sigma2 v)`` with the bristle state
    ``dz/dt = v - sigma0 |v| z / g(v)`` and
    ``g(v) = F_C + (F_S - F_C) exp(-(v / v_S)^2)``.

    Parameters
    ----------
    coulomb_N_m : float
        Coulomb level F_C per unit length [N/m].
    static_N_m : float
        Static (break-away) level F_S per unit length [N/m], >= F_C.
    stribeck_velocity_m_s : float
        Stribeck velocity v_S [m/s].
    viscous_Ns_m2 : float
        Viscous coefficient sigma2 per unit length [N s/m^2].
    bristle_stiffness_N_m2 : float
        Bristle stiffness sigma0 per unit length [N/m^2] (force per length per
        metre of bristle deflection).
    bristle_damping_Ns_m2 : float
        Bristle damping sigma1 per unit length [N s/m^2].
    """

    coulomb_N_m: float = 0.0
    static_N_m: float = 0.0
    stribeck_velocity_m_s: float = 1e-3
    viscous_Ns_m2: float = 0.0
    bristle_stiffness_N_m2: float = 1e5
    bristle_damping_Ns_m2: float = 0.0

    def __post_init__(self) -> None:
        o = "friction"
        require_nonnegative(o, "coulomb_N_m", self.coulomb_N_m)
        require_nonnegative(o, "static_N_m", self.static_N_m)
        if self.static_N_m < self.coulomb_N_m:
            raise ParameterError(
                f"friction.static_N_m = {self.static_N_m!r}: must be >= coulomb_N_m = "
                f"{self.coulomb_N_m!r}")
        require_positive(o, "stribeck_velocity_m_s", self.stribeck_velocity_m_s)
        require_nonnegative(o, "viscous_Ns_m2", self.viscous_Ns_m2)
        require_positive(o, "bristle_stiffness_N_m2", self.bristle_stiffness_N_m2)
        require_nonnegative(o, "bristle_damping_Ns_m2", self.bristle_damping_Ns_m2)

    @property
    def is_zero(self) -> bool:
        """True when the model produces no friction at all."""
        return self.coulomb_N_m == 0.0 and self.static_N_m == 0.0 and self.viscous_Ns_m2 == 0.0

    @classmethod
    def none(cls) -> "LuGreParams":
        """Frictionless contact."""
        return cls()


@dataclass(frozen=True)
class TissueParams:
    """Mechanical parameters of one tissue, in SI units.

    Parameters
    ----------
    name : str
        Short identifier.
    stiffness_Ks_N_m2 : float
        Kelvin-Voigt stiffness K_s per unit needle length [N/m^2] (eq. 23).
    damping_Cs_Ns_m2 : float
        Kelvin-Voigt damping C_s per unit needle length [N s/m^2] (eq. 23).
    youngs_modulus_Pa : float
        Tissue Young's modulus E from indentation [Pa].
    poisson_ratio : float
        Poisson ratio nu, in [0, 0.5).
    limiting_crack_speed_m_s : float
        Limiting crack speed V_l of (21) [m/s].
    K_I0_Pa_sqrt_m : float
        Dynamic stress intensity at zero velocity K_I0 of (21) [Pa sqrt(m)].
    crack_exponent_m : float
        Dynamic crack extension exponent m of (21) [-].
    friction : LuGreParams
        Needle-tissue friction per unit inserted length.
    source, notes : str
        Citation and remarks about the values.
    """

    name: str
    stiffness_Ks_N_m2: float
    damping_Cs_Ns_m2: float
    youngs_modulus_Pa: float
    poisson_ratio: float
    limiting_crack_speed_m_s: float
    K_I0_Pa_sqrt_m: float
    crack_exponent_m: float
    friction: LuGreParams = field(default_factory=LuGreParams)
    source: str = ""
    notes: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        o = "tissue"
        require_positive(o, "stiffness_Ks_N_m2", self.stiffness_Ks_N_m2)
        require_nonnegative(o, "damping_Cs_Ns_m2", self.damping_Cs_Ns_m2)
        require_positive(o, "youngs_modulus_Pa", self.youngs_modulus_Pa)
        require_range(o, "poisson_ratio", self.poisson_ratio, 0.0, 0.5, hi_open=True)
        require_positive(o, "limiting_crack_speed_m_s", self.limiting_crack_speed_m_s)
        require_nonnegative(o, "K_I0_Pa_sqrt_m", self.K_I0_Pa_sqrt_m)
        require_positive(o, "crack_exponent_m", self.crack_exponent_m)

    @property
    def plane_strain_modulus_Pa(self) -> float:
        """E' = E / (1 - nu^2) [Pa]."""
        return self.youngs_modulus_Pa / (1.0 - self.poisson_ratio**2)
