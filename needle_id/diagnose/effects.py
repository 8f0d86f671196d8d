"""The candidate-effect catalogue: named, documented extensions of the base model.

Every :class:`Effect` has 1-3 :class:`EffectParameter` (unit, bounds, null value)
and reduces *exactly* to the base model at its null values.  An implemented
effect acts through up to three hooks, each the identity at the null value:

``settings``  -- numerical or modelling choices of :class:`SimulationSettings`;
``tissue``    -- a change of :class:`TissueParams` (e.g. friction during insertion);
``observe``   -- a map from the simulated tip path ``(depth, deflection)`` to what
                 the camera reports (measurement effects);
``depth_error`` -- what the effect does to the depth stream: the camera's tracked
                 tip depth minus the robot's logged depth at the frame time, per
                 point of the true tip path (zero for the base model).

Effects that need new physics in the simulator kernel are listed with
``status="pending"`` and their planned form, so asking for them gives a clear
message instead of a silent no-op.  Forms, null values and justification:
``docs/diagnosis.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError
from ..model import SimulationSettings
from ..model.modes import MAX_MODES
from ..params import TissueParams

__all__ = ["EffectParameter", "Effect", "CATALOGUE", "get_effects", "implemented_effects",
           "pending_effects", "Curve"]

#: a tip path: (depth [m], deflection [m]) arrays, depth non-decreasing
Curve = tuple[NDArray, NDArray]


@dataclass(frozen=True)
class EffectParameter:
    """One parameter of a candidate effect.

    Parameters
    ----------
    name : str
        Identifier (SI unit in the name's doc, not in the value).
    unit : str
        SI unit of the value.
    bounds : (float, float)
        Search interval; it contains ``null``.
    null : float
        The value at which the effect vanishes (extended model == base model).
    doc : str
        One-line meaning.
    typical : float
        Typical magnitude, used to scale the optimiser (not a prior).
    choices : tuple of float, optional
        For discrete parameters (a modelling switch): the values tried besides
        ``null``; the parameter is then enumerated, not optimised.
    second_start : float, optional
        Where the refit also starts (besides ``null``) when the effect's null is a flat
        point of the misfit: e.g. SLS springs at relaxing fraction 0, where the relaxation
        time has no gradient and a gradient method started at the null never leaves it.
        The better of the two refits is kept (:func:`~needle_id.diagnose.model_adapter.refit`).
    """

    name: str
    unit: str
    bounds: tuple[float, float]
    null: float
    doc: str
    typical: float = 1.0
    choices: tuple[float, ...] | None = None
    second_start: float | None = None

    def __post_init__(self) -> None:
        lo, hi = self.bounds
        if not (lo <= self.null <= hi):
            raise ParameterError(f"effect parameter {self.name!r}: null {self.null} outside bounds {self.bounds}")
        if self.second_start is not None and not (lo <= self.second_start <= hi):
            raise ParameterError(f"effect parameter {self.name!r}: second start {self.second_start} outside "
                                 f"bounds {self.bounds}")

    @property
    def discrete(self) -> bool:
        """True for an enumerated switch."""
        return self.choices is not None


def _same_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return s


def _same_tissue(values: Mapping[str, float], t: TissueParams) -> TissueParams:
    return t


def _same_curve(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> Curve:
    return curve


def _no_depth_error(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> NDArray:
    return np.zeros_like(np.asarray(curve[0], float))


@dataclass(frozen=True)
class Effect:
    """A named candidate extension of the base model.

    Parameters
    ----------
    name : str
        Catalogue name (used by ``--effects``).
    physical_class : str
        Which class of unmodelled physics it stands for (issue 11's list).
    description : str
        The form, in one or two sentences.
    parameters : tuple of EffectParameter
        1-3 parameters.
    reference : str
        Section of ``docs/diagnosis.md`` documenting it.
    status : {"implemented", "pending"}
        ``"pending"``: needs kernel support; ``planned_form`` says what.
    planned_form : str
        For pending effects, the planned model form.
    settings, tissue, observe : callable
        Hooks (module-level functions, so an effect pickles to worker processes).
    upstream : str
        The upstream stage (``"friction"``) whose identified value the effect's one continuous
        parameter rescales: its null is that stage's estimate, not an exact value, so the decision
        rule also tests the fitted value against the null with the stage's uncertainty added
        (:mod:`~needle_id.diagnose.upstream`).  ``""``: the effect adds physics of its own.
    """

    name: str
    physical_class: str
    description: str
    parameters: tuple[EffectParameter, ...]
    reference: str
    status: str = "implemented"
    planned_form: str = ""
    settings: Callable[[Mapping[str, float], SimulationSettings], SimulationSettings] = field(
        default=_same_settings, repr=False)
    tissue: Callable[[Mapping[str, float], TissueParams], TissueParams] = field(default=_same_tissue, repr=False)
    observe: Callable[[Mapping[str, float], float, Curve], Curve] = field(default=_same_curve, repr=False)
    depth_error: Callable[[Mapping[str, float], float, Curve], NDArray] = field(default=_no_depth_error,
                                                                                  repr=False)
    upstream: str = ""

    def __post_init__(self) -> None:
        if not 1 <= len(self.parameters) <= 3:
            raise ParameterError(f"effect {self.name!r}: needs 1-3 parameters, has {len(self.parameters)}")
        if self.upstream and len([p for p in self.parameters if not p.discrete]) != 1:
            raise ParameterError(f"effect {self.name!r}: rescales the {self.upstream!r} stage, so it needs exactly "
                                 f"one continuous parameter (the scale)")
        if self.status not in ("implemented", "pending"):
            raise ParameterError(f"effect {self.name!r}: status must be 'implemented' or 'pending'")

    @property
    def implemented(self) -> bool:
        """True when the effect can be fitted now."""
        return self.status == "implemented"

    @property
    def changes_simulation(self) -> bool:
        """True when the effect acts on the simulator (settings or tissue), not only on the camera."""
        return self.settings is not _same_settings or self.tissue is not _same_tissue

    @property
    def null_values(self) -> dict[str, float]:
        """Parameter values at which the effect vanishes."""
        return {p.name: p.null for p in self.parameters}


# ---- hooks of the implemented effects --------------------------------------------------------

def _scale_observe(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> Curve:
    s = 1.0 + float(values["camera_scale_error"])
    return curve[0] * s, curve[1] * s


def _rotation_observe(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> Curve:
    th = float(values["camera_rotation_rad"])
    c, s = np.cos(th), np.sin(th)
    d, w = curve
    return c * d - s * w, s * d + c * w


def _clock_observe(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> Curve:
    return curve[0] + velocity_m_s * float(values["clock_offset_s"]), curve[1]


# depth stream (camera tip depth - robot depth at the frame's time stamp), on the true path (d, w)
def _scale_depth(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> NDArray:
    return float(values["camera_scale_error"]) * np.asarray(curve[0], float)


def _rotation_depth(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> NDArray:
    th = float(values["camera_rotation_rad"])
    d, w = np.asarray(curve[0], float), np.asarray(curve[1], float)
    return (np.cos(th) - 1.0) * d - np.sin(th) * w


def _clock_depth(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> NDArray:
    # the robot's depth is read tau late: at constant velocity it leads the camera's by V tau
    return np.full(np.asarray(curve[0]).shape, -velocity_m_s * float(values["clock_offset_s"]))


def _modes_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    extra = int(round(values["extra_modes"]))
    n = min(s.n_modes + extra, MAX_MODES)
    return s if n == s.n_modes else dataclasses.replace(s, n_modes=n)


def _follower_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return dataclasses.replace(s, tip_force="follower") if values["follower"] >= 0.5 else s


def _material_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return dataclasses.replace(s, damping_frame="material") if values["material_frame"] >= 0.5 else s


def _option_settings(names: tuple[str, ...], values: Mapping[str, float],
                     s: SimulationSettings) -> SimulationSettings:
    """``s`` with the model-extension options ``names`` set from ``values`` (``s`` itself when unchanged)."""
    kw = {k: float(values[k]) for k in names if float(values[k]) != getattr(s, k)}
    return dataclasses.replace(s, **kw) if kw else s


def _clearance_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return _option_settings(("template_clearance_m",), values, s)


def _torsion_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return _option_settings(("rotation_span_m", "rotation_delay_m"), values, s)


def _gradient_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return _option_settings(("stiffness_gradient_1_m",), values, s)


def _layer_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return _option_settings(("layer_depth_m", "layer_ratio"), values, s)


def _stiffening_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return _option_settings(("stiffening_1_m2",), values, s)


#: smallest SLS relaxation time the effect passes to the simulator [s]
SLS_MIN_TAU_S = 1e-3


def _sls_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    r = float(values["sls_ratio"])
    if r == 0.0:
        return s if s.sls_ratio == 0.0 else dataclasses.replace(s, sls_ratio=0.0, sls_tau_s=0.0)
    tau = max(float(values["sls_tau_s"]), SLS_MIN_TAU_S)
    return _option_settings(("sls_tau_s", "sls_ratio"), {"sls_tau_s": tau, "sls_ratio": r}, s)


def _curvature_settings(values: Mapping[str, float], s: SimulationSettings) -> SimulationSettings:
    return _option_settings(("pre_curvature_1_m", "base_angle_rad"), values, s)


def _curvature_observe(values: Mapping[str, float], velocity_m_s: float, curve: Curve) -> Curve:
    # a pre-curved needle starts with its tip off the clamp axis; the camera measures from the entry point
    if float(values["pre_curvature_1_m"]) == 0.0:
        return curve
    return curve[0], curve[1] - curve[1][0]


def _friction_tissue(values: Mapping[str, float], t: TissueParams) -> TissueParams:
    k = float(values["friction_scale"])
    if k == 1.0:
        return t
    f = t.friction
    fr = dataclasses.replace(f, coulomb_N_m=k * f.coulomb_N_m, static_N_m=k * f.static_N_m,
                             viscous_Ns_m2=k * f.viscous_Ns_m2)
    return dataclasses.replace(t, friction=fr)


_DOC = "docs/diagnosis.md"

CATALOGUE: dict[str, Effect] = {e.name: e for e in (
    # 9. measurement effects
    Effect("camera_scale", "measurement (camera)",
           "the camera's mm/px is off by a factor (1 + s): tracked depth and deflection are both scaled",
           (EffectParameter("camera_scale_error", "1", (-0.15, 0.15), 0.0, "relative scale error s", 0.03),),
           f"{_DOC}#camera_scale", observe=_scale_observe, depth_error=_scale_depth),
    Effect("camera_rotation", "measurement (camera)",
           "the insertion axis assumed by the tracker is rotated by theta in the image plane: "
           "(d, w) -> (d cos theta - w sin theta, d sin theta + w cos theta); also the rigid part of a "
           "base misalignment (needle and robot axis turned together)",
           (EffectParameter("camera_rotation_rad", "rad", (-0.1, 0.1), 0.0, "axis rotation theta", 0.01),),
           f"{_DOC}#camera_rotation", observe=_rotation_observe,
           depth_error=_rotation_depth),
    Effect("clock_offset", "measurement (camera-robot clock)",
           "depth assigned from the robot at a camera time off by tau: the tracked path is shifted by "
           "V tau along the depth axis (velocity-dependent)",
           (EffectParameter("clock_offset_s", "s", (-0.5, 0.5), 0.0, "clock offset tau", 0.05),),
           f"{_DOC}#clock_offset", observe=_clock_observe, depth_error=_clock_depth),
    # 10. numerical / modelling choices
    Effect("mode_count", "numerical (Galerkin modes)",
           "two more Galerkin modes than the fit used (capped at the kernel's maximum)",
           (EffectParameter("extra_modes", "1", (0.0, 2.0), 0.0, "added modes", 1.0, choices=(2.0,)),),
           f"{_DOC}#mode_count", settings=_modes_settings),
    Effect("follower_tip_force", "modelling (tip load)",
           "tip_force='follower': the transverse tip load turns with the tip (variationally consistent form)",
           (EffectParameter("follower", "1", (0.0, 1.0), 0.0, "0 resolved, 1 follower", 1.0, choices=(1.0,)),),
           f"{_DOC}#follower_tip_force", settings=_follower_settings),
    # 5. material-frame damping
    Effect("material_damping", "tissue (damping frame)",
           "damping_frame='material': C_s (dw/dt - V dw/dx), the tissue's own frame (MODEL-NOTES point 7)",
           (EffectParameter("material_frame", "1", (0.0, 1.0), 0.0, "0 body frame, 1 material frame", 1.0,
                            choices=(1.0,)),),
           f"{_DOC}#material_damping", settings=_material_settings),
    # 8. friction during insertion
    Effect("insertion_friction", "tissue (friction)",
           "LuGre force levels (Coulomb, static, viscous) during full insertions scaled by k against the "
           "friction test; bristle dynamics unchanged",
           (EffectParameter("friction_scale", "1", (0.2, 5.0), 1.0, "friction scale k", 0.5),),
           f"{_DOC}#insertion_friction", tissue=_friction_tissue, upstream="friction"),
    # kernel extensions (ModelOptions fields, docs/model.md "Model extensions")
    Effect("torsion_lag", "torsion of axial rotation",
           "the bevel turns late / over a finite depth span: its angle ramps from 0 to pi over the tip depths "
           "[d_r + delay, d_r + delay + span] and the transverse cutting force follows cos(angle)",
           (EffectParameter("rotation_span_m", "m", (0.0, 0.02), 0.0, "depth span of the turn", 0.005,
                            second_start=0.008),
            EffectParameter("rotation_delay_m", "m", (0.0, 0.02), 0.0, "depth delay of the turn", 0.005,
                            second_start=0.002)),
           f"{_DOC}#pending", settings=_torsion_settings),
    Effect("tissue_gradient", "depth-varying tissue (gradient)",
           "path-spring stiffness K_s exp(g d), d the depth below the surface",
           (EffectParameter("stiffness_gradient_1_m", "1/m", (-20.0, 20.0), 0.0, "dlnK_s/dd", 5.0),),
           f"{_DOC}#pending", settings=_gradient_settings),
    Effect("tissue_layer", "depth-varying tissue (layer)",
           "path-spring stiffness K_s (1 + (r - 1) H(d - d_l)): a stiffer or softer layer below depth d_l",
           (EffectParameter("layer_depth_m", "m", (0.0, 0.1), 0.0, "depth of the layer", 0.02, second_start=0.02),
            EffectParameter("layer_ratio", "1", (0.2, 5.0), 1.0, "stiffness ratio below the layer", 0.5,
                            second_start=2.0)),
           f"{_DOC}#pending", settings=_layer_settings),
    Effect("strain_stiffening", "nonlinear tissue springs",
           "strain-stiffening path springs: force per length K_s u (1 + b u^2), u the tissue deformation",
           (EffectParameter("stiffening_1_m2", "1/m^2", (0.0, 1e6), 0.0, "cubic coefficient", 1e4),),
           f"{_DOC}#pending", settings=_stiffening_settings),
    Effect("sls_springs", "viscoelasticity beyond Kelvin-Voigt",
           "standard-linear-solid path springs: each spring is an elastic arm (1 - r) K_s in parallel with a "
           "Maxwell arm r K_s of relaxation time tau (a held spring relaxes from K_s to (1 - r) K_s), next to "
           "the Kelvin-Voigt damper C_s; tau is floored at 1 ms (below that the arm is relaxed within a step)",
           (EffectParameter("sls_tau_s", "s", (0.0, 100.0), 0.0, "relaxation time", 5.0, second_start=5.0),
            EffectParameter("sls_ratio", "1", (0.0, 0.9), 0.0, "relaxing fraction of K_s", 0.3,
                            second_start=0.3)),
           f"{_DOC}#sls_springs", settings=_sls_settings),
    Effect("pre_curvature", "needle pre-curvature / base misalignment",
           "a needle bent at rest (rest shape kappa x^2/2 in the bending energy; the tip path is measured from "
           "the entry point), or the needle axis at an angle to the robot axis at the clamp (the cut path is "
           "carried sideways by angle (l - x)). The rigid part of a misalignment is camera_rotation.",
           (EffectParameter("pre_curvature_1_m", "1/m", (-1.0, 1.0), 0.0, "rest curvature", 0.1),
            EffectParameter("base_angle_rad", "rad", (-0.05, 0.05), 0.0, "base slope vs insertion axis", 0.01)),
           f"{_DOC}#pending", settings=_curvature_settings, observe=_curvature_observe),
    Effect("template_clearance", "template clearance (free play)",
           "free play of the needle in the template hole: template spring force zero within |w| < c, "
           "-K_t/l_t (w - c sign w) beyond (dead band)",
           (EffectParameter("template_clearance_m", "m", (0.0, 5e-4), 0.0, "radial free play", 1e-4,
                            second_start=1e-4),),
           f"{_DOC}#pending", settings=_clearance_settings),
)}


def implemented_effects() -> tuple[Effect, ...]:
    """The effects that can be fitted now."""
    return tuple(e for e in CATALOGUE.values() if e.implemented)


def pending_effects() -> tuple[Effect, ...]:
    """The effects listed but waiting for kernel support."""
    return tuple(e for e in CATALOGUE.values() if not e.implemented)


def get_effects(names: str | list[str] | tuple[str, ...] | None) -> tuple[tuple[Effect, ...], list[str]]:
    """Resolve ``--effects`` names.

    Returns
    -------
    effects : tuple of Effect
        The implemented effects asked for (all implemented ones for ``None``).
    messages : list of str
        One line per pending effect asked for (skipped, with its planned form).

    Raises
    ------
    ParameterError
        For a name that is not in the catalogue (the message lists the names).
    """
    if names is None:
        return implemented_effects(), []
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in names if n not in CATALOGUE]
    if unknown:
        raise ParameterError(f"unknown effect(s) {unknown}; the catalogue has: "
                             f"{', '.join(CATALOGUE)} (see docs/diagnosis.md)")
    out, msgs = [], []
    for n in dict.fromkeys(names):
        e = CATALOGUE[n]
        if e.implemented:
            out.append(e)
        else:
            msgs.append(f"effect {n!r} ({e.physical_class}) is pending: needs kernel support; planned form: "
                        f"{e.planned_form}")
    return tuple(out), msgs
