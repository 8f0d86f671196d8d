"""Needle parameter set (Euler-Bernoulli beam with a bevel tip)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

from ..errors import ParameterError, PresetWarning
from ._validate import require_nonnegative, require_positive, require_range

__all__ = ["NeedleParams"]

#: Relative mismatch between given and radius-derived A or I above which we warn.
_SECTION_TOLERANCE = 0.02


@dataclass(frozen=True)
class NeedleParams:
    """Geometry and material of the needle, in SI units.

    Parameters
    ----------
    name : str
        Short identifier.
    youngs_modulus_Pa : float
        Young's modulus E of the needle material [Pa].
    length_m : float
        Free length l from the carrier clamp to the tip [m].
    density_kg_m3 : float
        Material density rho [kg/m^3].
    outer_radius_m : float
        Outer radius [m].
    inner_radius_m : float
        Inner (lumen) radius [m]; 0 for a solid wire.
    bevel_angle_deg : float
        Bevel angle alpha [degree]; ``F_c_xi = F_c_eta * tan(alpha)``.
    cutting_width_m : float or None
        Cutting width w_c [m]; ``None`` means the outer diameter (paper, after (22)).
    printed_area_m2, printed_second_moment_m4 : float or None
        Section values as printed in a source.  They are *not* used by the model
        (A and I always follow from the radii); they are compared with the
        radius-derived values and a :class:`~needle_id.errors.PresetWarning` is
        issued when they differ by more than 2 %.
    source : str
        Citation of where the values come from.
    notes : str
        Known issues with the printed values.
    """

    name: str
    youngs_modulus_Pa: float
    length_m: float
    density_kg_m3: float
    outer_radius_m: float
    inner_radius_m: float = 0.0
    bevel_angle_deg: float = 20.0
    cutting_width_m: float | None = None
    printed_area_m2: float | None = None
    printed_second_moment_m4: float | None = None
    source: str = ""
    notes: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        owner = "needle"
        require_positive(owner, "youngs_modulus_Pa", self.youngs_modulus_Pa)
        require_positive(owner, "length_m", self.length_m)
        require_positive(owner, "density_kg_m3", self.density_kg_m3)
        require_positive(owner, "outer_radius_m", self.outer_radius_m)
        require_nonnegative(owner, "inner_radius_m", self.inner_radius_m)
        if self.inner_radius_m >= self.outer_radius_m:
            raise ParameterError(
                f"needle.inner_radius_m = {self.inner_radius_m!r}: must be smaller than "
                f"outer_radius_m = {self.outer_radius_m!r}")
        require_range(owner, "bevel_angle_deg", self.bevel_angle_deg, 0.0, 90.0,
                      lo_open=True, hi_open=True)
        if self.cutting_width_m is not None:
            require_positive(owner, "cutting_width_m", self.cutting_width_m)
        for label, printed, derived in (
            ("A", self.printed_area_m2, self.area_m2),
            ("I", self.printed_second_moment_m4, self.second_moment_m4),
        ):
            if printed is None:
                continue
            require_positive(owner, f"printed {label}", printed)
            rel = abs(printed - derived) / derived
            if rel > _SECTION_TOLERANCE:
                warnings.warn(
                    f"needle '{self.name}': printed {label} = {printed:.4g} differs by "
                    f"{100 * rel:.1f}% from the value {derived:.4g} derived from the radii; "
                    "the model uses the radius-derived value",
                    PresetWarning, stacklevel=3)

    # ---- derived quantities -------------------------------------------------
    @property
    def area_m2(self) -> float:
        """Cross-section area A = pi (r_out^2 - r_in^2) [m^2]."""
        return math.pi * (self.outer_radius_m**2 - self.inner_radius_m**2)

    @property
    def second_moment_m4(self) -> float:
        """Second moment of area I = pi/4 (r_out^4 - r_in^4) [m^4]."""
        return math.pi / 4.0 * (self.outer_radius_m**4 - self.inner_radius_m**4)

    @property
    def bending_stiffness_Nm2(self) -> float:
        """Flexural rigidity E I [N m^2]."""
        return self.youngs_modulus_Pa * self.second_moment_m4

    @property
    def mass_per_length_kg_m(self) -> float:
        """Mass per unit length rho A [kg/m]."""
        return self.density_kg_m3 * self.area_m2

    @property
    def bevel_angle_rad(self) -> float:
        """Bevel angle alpha [rad]."""
        return math.radians(self.bevel_angle_deg)

    @property
    def effective_cutting_width_m(self) -> float:
        """Cutting width w_c [m] (outer diameter unless given)."""
        return self.cutting_width_m if self.cutting_width_m is not None else 2.0 * self.outer_radius_m

    @property
    def bevel_length_m(self) -> float:
        """Axial length of the bevel l_b = w_c / tan(alpha) [m]."""
        return self.effective_cutting_width_m / math.tan(self.bevel_angle_rad)

    @property
    def cantilever_stiffness_N_m(self) -> float:
        """Static tip stiffness of the free clamped needle, 3 E I / l^3 [N/m]."""
        return 3.0 * self.bending_stiffness_Nm2 / self.length_m**3
