"""The model's needle shape after a stepped, quasi-static insertion (held stops).

The simulator (:func:`needle_id.model.simulate`) is run once per parameter set
over the whole protocol of the experiment: insertion at ``speed_m_s`` to the first
stop, a hold of ``hold_s``, insertion to the next stop, and so on.  Each stop's
shape is ``w(x)`` at the end of its hold, when the Kelvin-Voigt springs have
settled (the hold lasts many ``C_s/K_s``; :func:`stepped_shapes` checks the tip moved
less than ``settle_tolerance_m`` over the last 10 % of each hold and refuses
otherwise).  Friction is off: it acts on the shape only through the axial load and
no force was recorded to set it.  The cutting force magnitude ``F_c`` is set
directly (``K_I0`` is solved from it at the insertion speed), so the parameters of
the shape are ``K_s`` and ``F_c`` (and optionally the catalogue's pre-curvature and
base angle).  ``C_s`` and the insertion speed, which shape the cut path, are fixed
assumptions (not recorded); their effect is reported by :mod:`.compare`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...errors import ParameterError
from ...params import NeedleParams, TissueParams
from ...params.tissue import LuGreParams

__all__ = ["NEEDLE_RADIUS_M", "NEEDLE_E_PA", "ShapeModel", "ShapeParams", "stepped_profile", "stepped_shapes"]

#: Needle outer radius [m] (0.9 mm diameter, solid, as the lab's shape code assumes).
NEEDLE_RADIUS_M = 0.45e-3
#: Young's modulus assumed by the lab (stainless steel 304) [Pa].
NEEDLE_E_PA = 200e9


@dataclass(frozen=True)
class ShapeParams:
    """Parameters a shape fit varies.

    Attributes
    ----------
    K_s_N_m2 : float
        Tissue stiffness per unit length [N/m^2].
    F_c_N : float
        Cutting force magnitude at the tip [N] (transverse part ``F_c cos(alpha)``).
    pre_curvature_1_m : float
        Needle pre-curvature [1/m] (catalogue extension; 0 = straight needle).
    base_angle_rad : float
        Base (insertion-axis) misalignment [rad] (catalogue extension).
    """

    K_s_N_m2: float
    F_c_N: float
    pre_curvature_1_m: float = 0.0
    base_angle_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("K_s_N_m2", "F_c_N"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"ShapeParams.{name} must be finite and > 0, got {v!r}")
        for name in ("pre_curvature_1_m", "base_angle_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(f"ShapeParams.{name} must be finite")


@dataclass(frozen=True)
class ShapeModel:
    """Fixed assumptions of the quasi-static shape model.

    Attributes
    ----------
    length_m : float
        Needle length (``needle_params.json``: 90 mm); the carrier clamps the base, so
        at the 90 mm stop no needle is left outside the tissue.
    bevel_angle_deg : float
        Bevel angle (not recorded; project default 20 deg).
    damping_Cs_Ns_m2 : float
        Tissue damping (not recorded; plastisol Table I, 8.01e4).
    speed_m_s : float
        Insertion speed between stops (not recorded; 1 mm/s assumed).
    hold_tau : float
        Hold at each stop, in Kelvin-Voigt time constants ``C_s/K_s`` (at least 5 s).
    n_modes : int
        Galerkin modes.
    tolerance_m : float or None
        Adaptive step tolerance (None: the solver default).
    settle_tolerance_m : float
        Largest tip motion over the last 10 % of a hold that still counts as settled.
    guide_length_m : float
        0 (default): the carrier clamp is the only support, so a needle of ``length_m``
        hangs free over ``length_m - X`` outside the tissue.  > 0: an entry guide of
        this length (needle-id's template, 1e7 N/m, ending 0.5 mm above the surface)
        holds the needle, and the model needle is lengthened by the guide plus 1 mm so
        the carrier stays behind it (the lab's set-up is not documented; a guide at the
        phantom is usual and is what the lab's own shape model assumes at the entry).
    """

    length_m: float = 0.09
    bevel_angle_deg: float = 20.0
    damping_Cs_Ns_m2: float = 8.01e4
    speed_m_s: float = 1e-3
    hold_tau: float = 15.0
    n_modes: int = 6
    tolerance_m: float | None = None
    settle_tolerance_m: float = 2e-6
    guide_length_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("length_m", "damping_Cs_Ns_m2", "speed_m_s", "hold_tau", "settle_tolerance_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"ShapeModel.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.guide_length_m) and 0.0 <= self.guide_length_m < 0.05):
            raise ParameterError(f"ShapeModel.guide_length_m must be in [0, 0.05) m, got {self.guide_length_m!r}")
        if not (isinstance(self.n_modes, int) and self.n_modes >= 2):
            raise ParameterError(f"ShapeModel.n_modes must be an integer >= 2, got {self.n_modes!r}")

    @property
    def model_length_m(self) -> float:
        """Length of the simulated needle [m] (``length_m``, plus the guide and 1 mm with a guide)."""
        return self.length_m + (self.guide_length_m + 1e-3 if self.guide_length_m > 0 else 0.0)

    def template(self):
        """The entry guide as a :class:`~needle_id.params.TemplateParams`, or None."""
        from ...params import TemplateParams

        if self.guide_length_m <= 0:
            return None
        return TemplateParams(stiffness_N_m=1e7, length_m=self.guide_length_m, distance_m=5e-4,
                              source="entry guide assumed by the shape check")

    def hold_s(self, p: ShapeParams) -> float:
        """Hold at each stop [s]: ``hold_tau * C_s / K_s``, at least 5 s."""
        return max(5.0, self.hold_tau * self.damping_Cs_Ns_m2 / p.K_s_N_m2)

    def needle(self) -> NeedleParams:
        """The 0.9 mm solid steel needle."""
        return NeedleParams(name="amiro-3CH-3AA (0.9 mm, assumed solid)", youngs_modulus_Pa=NEEDLE_E_PA,
                            length_m=self.model_length_m, density_kg_m3=8000.0,
                            outer_radius_m=NEEDLE_RADIUS_M, bevel_angle_deg=self.bevel_angle_deg)

    def tissue(self, p: ShapeParams) -> TissueParams:
        """Tissue with ``K_s``, this model's ``C_s``, no friction, and ``K_I0`` giving ``F_c``."""
        from ...model.forces import cutting_force_N

        base = TissueParams(name="amiro-phantom (unknown)", stiffness_Ks_N_m2=p.K_s_N_m2,
                            damping_Cs_Ns_m2=self.damping_Cs_Ns_m2, youngs_modulus_Pa=25.6e3,
                            poisson_ratio=0.49, limiting_crack_speed_m_s=0.177, K_I0_Pa_sqrt_m=1000.0,
                            crack_exponent_m=0.851, friction=LuGreParams())
        f1 = float(cutting_force_N(np.array([self.speed_m_s]), base, self.needle())[0])
        return dataclasses.replace(base, K_I0_Pa_sqrt_m=1000.0 * math.sqrt(p.F_c_N / f1))


def stepped_profile(depths_m: tuple[float, ...], speed_m_s: float, hold_s: float):
    """Carrier position: insert at ``speed_m_s`` to each depth in turn and hold ``hold_s``."""
    from ...model import InsertionProfile

    t, x = [0.0], [0.0]
    for d in depths_m:
        if not d > x[-1]:
            raise ParameterError(f"stop depths must increase, got {depths_m!r}")
        t.append(t[-1] + (d - x[-1]) / speed_m_s)
        x.append(d)
        t.append(t[-1] + hold_s)
        x.append(d)
    return InsertionProfile.from_samples(t, x, label="stepped " + ", ".join(f"{1e3 * d:g}" for d in depths_m) + " mm")


def stepped_shapes(model: ShapeModel, p: ShapeParams, depths_m: tuple[float, ...],
                   x_m: tuple[NDArray, ...], step_m: float | None = None) -> tuple[NDArray, ...]:
    """Model deflection ``w(x)`` [m] at the end of each stop's hold, at needle coordinates ``x_m[i]``.

    ``step_m`` steps the insertion on a fixed grid of that nominal step (smooth in the
    parameters, for fitting); ``None`` uses the adaptive solver (``model.tolerance_m``).

    Raises
    ------
    ParameterError
        If a hold did not settle (tip still moving by more than ``settle_tolerance_m``).
    """
    from ...model import ModelOptions, SolverSettings, simulate

    hold = model.hold_s(p)
    prof = stepped_profile(depths_m, model.speed_m_s, hold)
    res = simulate(model.needle(), model.tissue(p), prof, template=model.template(),
                   options=ModelOptions(pre_curvature_1_m=p.pre_curvature_1_m, base_angle_rad=p.base_angle_rad,
                                        allow_implausible_force=True),
                   solver=(SolverSettings(n_modes=model.n_modes, tolerance_m=model.tolerance_m) if step_m is None
                           else SolverSettings(n_modes=model.n_modes, stepping="fixed", step_m=step_m)))
    out = []
    t_end = prof.time_s[2::2]
    for i, te in enumerate(t_end):
        t_late = te - 0.1 * hold
        tip = model.model_length_m
        move = abs(float(res.shape([tip], te)[0] - res.shape([tip], t_late)[0]))
        if move > model.settle_tolerance_m:
            raise ParameterError(f"stop {1e3 * depths_m[i]:g} mm did not settle: the tip moved {1e6 * move:.3g} um "
                                 f"over the last 10 % of the {hold:g} s hold (K_s = {p.K_s_N_m2:.3g}, "
                                 f"C_s = {model.damping_Cs_Ns_m2:.3g}); raise hold_tau")
        out.append(np.asarray(res.shape(np.clip(x_m[i], 0.0, model.model_length_m), te)))
    return tuple(out)
