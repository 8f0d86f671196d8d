"""Pluggable truth model of the virtual rig: any Python callable in place of the simulator.

A truth TOML may name the model that renders the insertions::

    [model]
    callable = "my_package.my_module:my_model"     # module:function
    [model.parameters]                             # free table, passed through
    nonlinear_k = 2.0e4

The callable is called once per friction, cutting and insertion experiment
with one :class:`TruthModelInput` (parameters and insertion in) and returns a
:class:`TruthModelOutput` (needle shape over time and base forces out); the
rig then passes that through the same sensor, encoder and camera models as
for its own simulator.  Without ``[model]`` (or with ``callable = ""``) the
rig runs needle-id's simulator, byte-identically to before.  The protocol is
documented in ``docs/datasets.md`` ("Pluggable truth model").
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from ...errors import ParameterError
from ...model import InsertionProfile, ModelOptions, RotationSchedule
from ...params import CarrierParams, NeedleParams, TemplateParams, TissueParams

__all__ = ["TruthModelInput", "TruthModelOutput", "resolve_truth_model", "run_truth_model"]


@dataclass(frozen=True)
class TruthModelInput:
    """What a truth model gets for one experiment (SI units throughout).

    Attributes
    ----------
    kind : {"friction", "cutting", "insertion"}
        Experiment kind (a cutting test uses a short, rigid needle).
    experiment_id : str
        The manifest id, e.g. ``"ins-v05-rot40-r1"``.
    needle, tissue : NeedleParams, TissueParams
        The needle and this trial's (scattered) tissue parameters.
    profile : InsertionProfile
        Carrier position X(t) [m] over the whole record (t = 0 at its start,
        the tip at the tissue surface at X = 0); includes the rests.
    rotations : RotationSchedule
        The 180-degree axial rotations and the initial bevel sign.
    template : TemplateParams or None
        The grid template of template runs.
    carrier : CarrierParams
        Carrier mass (its inertia belongs in ``Fx``).
    options : ModelOptions
        The truth's ``[effects]`` (a foreign model may ignore them).
    n_modes, step_m : int, float
        The truth's ``[simulation]`` numerics (a hint; a foreign model may ignore them).
    parameters : dict
        The free ``[model.parameters]`` table of the truth file.
    """

    kind: str
    experiment_id: str
    needle: NeedleParams
    tissue: TissueParams
    profile: InsertionProfile
    rotations: RotationSchedule
    template: TemplateParams | None
    carrier: CarrierParams
    options: ModelOptions
    n_modes: int
    step_m: float
    parameters: dict[str, Any] = field(default_factory=dict, hash=False)


@dataclass(frozen=True, eq=False)
class TruthModelOutput:
    """What a truth model returns: needle shape over time and base loads.

    Attributes
    ----------
    time_s : ndarray (N,)
        Increasing times covering ``[0, profile.duration_s]``.
    x_m : ndarray (M,)
        Needle coordinates from the clamp (0) to the tip (needle length), increasing, M >= 2.
    deflection_m : ndarray (N, M)
        Lateral needle deflection w(x, t) [m] in the needle plane (positive =
        the initial bevel-force side); the tip is the last column.
    Fx_N, Fy_N, Mz_Nm : ndarray (N,)
        Loads on the carrier's F/T sensor, as needle-id's simulator reports
        them (``SimulationResult.Fx_N`` etc.): ``Fx`` axial, positive pushing
        in, including the carrier inertia ``m_c dV/dt``; ``Fy`` lateral; ``Mz``
        about the clamp, including the needle's own inertia.
    cutting_axial_N : ndarray (N,), optional
        Axial cutting force, only recorded into ``truth.toml`` (cutting tests).
    """

    time_s: NDArray
    x_m: NDArray
    deflection_m: NDArray
    Fx_N: NDArray
    Fy_N: NDArray
    Mz_Nm: NDArray
    cutting_axial_N: NDArray | None = None

    def check(self, where: str, duration_s: float, length_m: float) -> "TruthModelOutput":
        """Arrays as float, validated against the protocol; raises ``ParameterError`` naming ``where``."""
        t = np.asarray(self.time_s, float)
        x = np.asarray(self.x_m, float)
        w = np.asarray(self.deflection_m, float)
        bad = None
        if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0):
            bad = "time_s must be a 1-D increasing array of at least 2 times"
        elif t[0] > 1e-9 or t[-1] < duration_s - 1e-9:
            bad = f"time_s covers [{t[0]:g}, {t[-1]:g}] s, not the record [0, {duration_s:g}] s"
        elif x.ndim != 1 or x.size < 2 or np.any(np.diff(x) <= 0) or abs(x[0]) > 1e-12 \
                or abs(x[-1] - length_m) > 1e-9 * max(length_m, 1.0):
            bad = f"x_m must increase from 0 to the needle length {length_m:g} m"
        elif w.shape != (t.size, x.size):
            bad = f"deflection_m has shape {w.shape}, expected {(t.size, x.size)} (times, x)"
        arrays = {}
        for name in ("Fx_N", "Fy_N", "Mz_Nm", "cutting_axial_N"):
            v = getattr(self, name)
            if v is None and name == "cutting_axial_N":
                continue
            a = np.asarray(v, float)
            if bad is None and a.shape != t.shape:
                bad = f"{name} has shape {a.shape}, expected {t.shape}"
            arrays[name] = a
        if bad is None and not all(np.all(np.isfinite(a)) for a in (t, x, w, *arrays.values())):
            bad = "non-finite values in the output"
        if bad:
            raise ParameterError(f"truth model {where}: {bad}")
        return TruthModelOutput(t, x, w, arrays["Fx_N"], arrays["Fy_N"], arrays["Mz_Nm"],
                                arrays.get("cutting_axial_N"))


class ForeignRun:
    """A :class:`TruthModelOutput` with the few ``SimulationResult`` members the rig uses."""

    def __init__(self, out: TruthModelOutput, depth_m: NDArray) -> None:
        self.out = out
        self.time_s = out.time_s
        self.depth_m = depth_m
        self.Fx_N, self.Fy_N, self.Mz_Nm = out.Fx_N, out.Fy_N, out.Mz_Nm
        self.tip_deflection_m = out.deflection_m[:, -1]
        self.length_m = float(out.x_m[-1])
        self.cutting_axial_N = out.cutting_axial_N

    @property
    def final_tip_deflection_m(self) -> float:
        """Tip deflection at the end of the record [m]."""
        return float(self.tip_deflection_m[-1])

    def tip_deflection_at_depth(self, depth_m: NDArray) -> NDArray:
        """Tip deflection when the tip first reached each depth [m] (as ``SimulationResult``)."""
        x = np.maximum.accumulate(self.depth_m)
        keep = np.concatenate([[True], np.diff(x) > 0])
        return np.interp(np.asarray(depth_m, float), x[keep], self.tip_deflection_m[keep])

    def deflection_integral(self) -> NDArray:
        """``int_0^l w dx`` per time [m^2] (the needle-inertia term of Mz)."""
        return np.trapezoid(self.out.deflection_m, self.out.x_m, axis=1)

    def shape(self, x_m: NDArray, t_s: float) -> NDArray:
        """Deflection at needle coordinates ``x_m`` and time ``t_s`` (linear in t and x)."""
        t = self.time_s
        k = int(np.clip(np.searchsorted(t, t_s) - 1, 0, t.size - 2))
        f = float(np.clip((t_s - t[k]) / (t[k + 1] - t[k]), 0.0, 1.0))
        row = (1.0 - f) * self.out.deflection_m[k] + f * self.out.deflection_m[k + 1]
        return np.interp(np.asarray(x_m, float), self.out.x_m, row)


def resolve_truth_model(spec: str) -> Callable[[TruthModelInput], TruthModelOutput]:
    """Import the callable ``"module:function"`` (``ParameterError`` with the reason otherwise)."""
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ParameterError(f"truth: [model] callable = {spec!r}: must be 'module:function'")
    mod_name, fn_name = spec.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:  # noqa: BLE001 - any import failure is a bad truth file
        raise ParameterError(f"truth: [model] callable = {spec!r}: cannot import {mod_name!r}: {exc}") from None
    fn = mod
    for part in fn_name.split("."):
        fn = getattr(fn, part, None)
        if fn is None:
            raise ParameterError(f"truth: [model] callable = {spec!r}: {mod_name!r} has no {fn_name!r}")
    if not callable(fn):
        raise ParameterError(f"truth: [model] callable = {spec!r}: {fn_name!r} is not callable")
    return fn


def run_truth_model(spec: str, inp: TruthModelInput) -> ForeignRun:
    """Call the truth model ``spec`` on ``inp``; the checked output as a rig run."""
    fn = resolve_truth_model(spec)
    out = fn(inp)
    where = f"{spec!r} ({inp.experiment_id})"
    if not isinstance(out, TruthModelOutput):
        raise ParameterError(f"truth model {where}: returned {type(out).__name__}, "
                             "expected needle_id.data.rig.truth_model.TruthModelOutput")
    out = out.check(where, inp.profile.duration_s, inp.needle.length_m)
    return ForeignRun(out, inp.profile.position(out.time_s))
