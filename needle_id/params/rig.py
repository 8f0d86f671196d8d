"""Parameter sets of the rig: grid template and carrier."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ParameterError
from ._validate import require_nonnegative, require_positive

__all__ = ["TemplateParams", "CarrierParams"]


@dataclass(frozen=True)
class TemplateParams:
    """Grid template, modelled as a stiff spring distributed over its length.

    Parameters
    ----------
    stiffness_N_m : float
        Total stiffness K_t [N/m]; the distributed stiffness is ``K_t / l_t``
        [N/m^2] (MODEL-NOTES point 5).
    length_m : float
        Template thickness l_t along the needle [m].
    distance_m : float
        Gap d_t between the template and the tissue surface [m].
    source : str
        Citation.
    """

    stiffness_N_m: float = 1e8
    length_m: float = 0.02
    distance_m: float = 0.005
    source: str = ""

    def __post_init__(self) -> None:
        require_positive("template", "stiffness_N_m", self.stiffness_N_m)
        require_positive("template", "length_m", self.length_m)
        require_nonnegative("template", "distance_m", self.distance_m)

    @property
    def distributed_stiffness_N_m2(self) -> float:
        """K_t / l_t [N/m^2]."""
        return self.stiffness_N_m / self.length_m


@dataclass(frozen=True)
class CarrierParams:
    """Rigid carrier (the robot's needle holder).

    Parameters
    ----------
    mass_kg : float
        Carrier mass m_c [kg].
    gravity_m_s2 : float
        Component of gravity along the carrier's y axis [m/s^2]; 0 when the
        insertion plane is horizontal or the force sensor is tared (default).
    """

    mass_kg: float = 0.045
    gravity_m_s2: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        require_nonnegative("carrier", "mass_kg", self.mass_kg)
        if isinstance(self.gravity_m_s2, bool) or not math.isfinite(self.gravity_m_s2):
            raise ParameterError(f"carrier.gravity_m_s2 = {self.gravity_m_s2!r}: must be a finite number")
