"""Declarative pipeline files (``pipelines/*.toml``): which experiments calibrate, solver
settings and model options.

The default pipeline ships inside the package (``needle_id/pipelines/``), so an
installed wheel finds it; ``pipelines/`` of the source tree holds the same file
for users to copy (a test keeps the two identical).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import DatasetError, NeedleIdError
from ..identify.fittable import FITTABLE_PARAMETERS, FRICTION_REMOVALS
from ..io.toml import TOMLDecodeError, read_toml
from ..io.toml_check import TomlChecker

__all__ = ["PipelineConfig", "load_pipeline", "DEFAULT_PIPELINE", "PACKAGED_PIPELINES", "MODEL_OPTIONS"]

#: Pipeline files shipped with the package.
PACKAGED_PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"

#: The pipeline used when none is given.
DEFAULT_PIPELINE = PACKAGED_PIPELINES / "paper-protocol.toml"

#: SimulationSettings fields a pipeline's ``[fit]`` table sets (numerics), not ``[model]``.
_NUMERICS_IN_FIT = {"n_modes": "fit.n_modes", "step_m": "fit.step_mm"}


def _model_option_names() -> tuple[str, ...]:
    try:
        from ..model.settings import ModelOptions
    except ImportError:          # older model package: every flat setting but the numerics of [fit]
        from ..model import SimulationSettings

        return tuple(f.name for f in dataclasses.fields(SimulationSettings) if f.name not in _NUMERICS_IN_FIT)
    return tuple(f.name for f in dataclasses.fields(ModelOptions))


#: Names a ``[model]`` table may set: the fields of :class:`needle_id.model.ModelOptions` (physics).
MODEL_OPTIONS = _model_option_names()

_SCHEMA = "needle-id pipeline 1"


@dataclass(frozen=True)
class PipelineConfig:
    """A parsed pipeline file (see ``pipelines/paper-protocol.toml``)."""

    name: str
    description: str
    calibration_velocities_mm_s: tuple[float, ...]
    calibration_rotations: bool = False
    calibration_template: bool = False
    free: tuple[str, ...] = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
    n_modes: int = 6
    step_mm: float = 0.2
    entry: str = "ramped"
    n_starts: int = 3
    seed: int = 0
    profile_intervals: bool = True
    grid_step_mm: float = 1.0
    min_depth_mm: float = 3.0
    design_target: float = 0.05
    cutting_friction_removal: str = FRICTION_REMOVALS[0]
    tracking_axis: str = "auto"
    model: tuple[tuple[str, Any], ...] = ()
    source: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def as_settings(self) -> dict[str, Any]:
        """Everything that changes results (part of the stage cache keys)."""
        return {k: v for k, v in self.__dict__.items() if k not in ("raw", "source", "description")}

    @property
    def model_options(self) -> dict[str, Any]:
        """Model options passed to :class:`SimulationSettings` (``entry`` and the ``[model]`` table)."""
        return dict(entry=self.entry, **dict(self.model))

    def simulation_settings(self):
        """The :class:`SimulationSettings` of the final fit, validation and diagnosis.

        Adaptive steps at the accuracy level of ``fit.step_mm`` (the final fit
        steps adaptively too, so validation predicts with the numerics it was fitted with).
        """
        from ..model import SimulationSettings

        return SimulationSettings(n_modes=self.n_modes, step_m=1e-3 * self.step_mm, stepping="adaptive",
                                  **self.model_options)


#: Python type asked for by :func:`_get` -> schema type of :class:`~needle_id.io.toml_check.TomlChecker`.
_KINDS = {dict: "table", list: "list", int: "int", float: "num", str: "text", bool: "bool"}


def _get(table: dict, key: str, kind: type, path: Path, where: str, default: Any = None,
         required: bool = False) -> Any:
    """``table[key]`` checked by the one TOML checker (raises the DatasetError naming file and key)."""
    if key not in table:
        if required:
            raise DatasetError(f"missing key {where}{key}", path=path)
        return default
    chk = TomlChecker(path)
    ok, v = chk.value(f"{where}{key}", table[key], _KINDS[kind])
    if not ok:
        raise chk.errors[0]
    return v


def load_pipeline(path: str | Path | None = None) -> PipelineConfig:
    """Read and check a pipeline file; an invalid file raises DatasetError naming the key."""
    path = Path(path) if path is not None else DEFAULT_PIPELINE
    try:
        raw = read_toml(path)
    except OSError as exc:
        raise DatasetError(f"cannot read pipeline file: {exc.strerror or exc}", path=path) from None
    except TOMLDecodeError as exc:
        raise DatasetError(f"not valid TOML: {exc}", path=path) from None
    allowed = {"schema", "name", "description", "calibration", "fit", "cutting", "tracking", "model"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise DatasetError(f"unknown top-level key(s) {unknown}; allowed {sorted(allowed)}", path=path)
    if raw.get("schema") != _SCHEMA:
        raise DatasetError(f"schema = {raw.get('schema')!r}: expected {_SCHEMA!r}", path=path)
    cal = _get(raw, "calibration", dict, path, "", required=True)
    fit = _get(raw, "fit", dict, path, "", default={})
    trk = _get(raw, "tracking", dict, path, "", default={})
    cut = _get(raw, "cutting", dict, path, "", default={})
    for tname, table, keys in (("calibration.", cal, {"velocities_mm_s", "rotations", "template"}),
                               ("fit.", fit, {"free", "n_modes", "step_mm", "entry", "n_starts", "seed",
                                              "profile_intervals", "grid_step_mm", "min_depth_mm",
                                              "design_target"}),
                               ("cutting.", cut, {"friction_removal"}),
                               ("tracking.", trk, {"axis"})):
        extra = sorted(set(table) - keys)
        if extra:
            raise DatasetError(f"unknown key(s) {[tname + k for k in extra]}", path=path)
    vel = _get(cal, "velocities_mm_s", list, path, "calibration.", required=True)
    if not vel or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in vel):
        raise DatasetError("calibration.velocities_mm_s must be a non-empty list of positive numbers", path=path)
    free = tuple(_get(fit, "free", list, path, "fit.", default=["stiffness_Ks_N_m2", "damping_Cs_Ns_m2"]))
    bad = [f for f in free if f not in FITTABLE_PARAMETERS]
    if bad or not free:
        raise DatasetError(f"fit.free = {list(free)}: choose from {list(FITTABLE_PARAMETERS)}", path=path)
    n_modes = _get(fit, "n_modes", int, path, "fit.", default=6)
    if not 1 <= n_modes <= 8:
        raise DatasetError(f"fit.n_modes = {n_modes}: must be in 1..8", path=path)
    entry = _get(fit, "entry", str, path, "fit.", default="ramped")
    if entry not in ("ramped", "literal"):
        raise DatasetError(f"fit.entry = {entry!r}: must be 'ramped' or 'literal'", path=path)
    step = _get(fit, "step_mm", float, path, "fit.", default=0.2)
    if not 0 < step <= 10:
        raise DatasetError(f"fit.step_mm = {step}: must lie in (0, 10]", path=path)
    n_starts = _get(fit, "n_starts", int, path, "fit.", default=3)
    if n_starts < 1:
        raise DatasetError("fit.n_starts must be >= 1", path=path)
    design_target = _get(fit, "design_target", float, path, "fit.", default=0.05)
    if not 0 < design_target < 1:
        raise DatasetError(f"fit.design_target = {design_target}: a relative 95 % half-width in (0, 1), "
                           "e.g. 0.05", path=path)
    friction_removal = _get(cut, "friction_removal", str, path, "cutting.", default=FRICTION_REMOVALS[0])
    if friction_removal not in FRICTION_REMOVALS:
        raise DatasetError(f"cutting.friction_removal = {friction_removal!r}: must be one of "
                           f"{', '.join(map(repr, FRICTION_REMOVALS))}", path=path)
    model = _model_table(_get(raw, "model", dict, path, "", default={}), entry, "entry" in fit, path)
    entry = model.pop("entry", entry)
    return PipelineConfig(
        name=_get(raw, "name", str, path, "", default=path.stem),
        description=_get(raw, "description", str, path, "", default=""),
        calibration_velocities_mm_s=tuple(float(v) for v in vel),
        calibration_rotations=_get(cal, "rotations", bool, path, "calibration.", default=False),
        calibration_template=_get(cal, "template", bool, path, "calibration.", default=False),
        free=free, n_modes=n_modes, step_mm=step, entry=entry, n_starts=n_starts,
        seed=_get(fit, "seed", int, path, "fit.", default=0),
        profile_intervals=_get(fit, "profile_intervals", bool, path, "fit.", default=True),
        grid_step_mm=_get(fit, "grid_step_mm", float, path, "fit.", default=1.0),
        min_depth_mm=_get(fit, "min_depth_mm", float, path, "fit.", default=3.0),
        design_target=design_target, cutting_friction_removal=friction_removal,
        tracking_axis=_get(trk, "axis", str, path, "tracking.", default="auto"),
        model=tuple(sorted(model.items())), source=str(path), raw=raw)


def _model_table(table: dict[str, Any], entry: str, entry_in_fit: bool, path: Path) -> dict[str, Any]:
    """Check a ``[model]`` table: option names of SimulationSettings, values it accepts."""
    from ..model import SimulationSettings

    for k in table:
        if k in _NUMERICS_IN_FIT:
            raise DatasetError(f"model.{k}: a numerical setting, set {_NUMERICS_IN_FIT[k]} instead", path=path)
        if k not in MODEL_OPTIONS and k in {f.name for f in dataclasses.fields(SimulationSettings)}:
            raise DatasetError(f"model.{k}: a solver setting, not a model option; [model] takes "
                               f"{', '.join(MODEL_OPTIONS)}", path=path)
        if k not in MODEL_OPTIONS:
            raise DatasetError(f"unknown model option model.{k}; known: {', '.join(MODEL_OPTIONS)}", path=path)
    if "entry" in table and entry_in_fit:
        raise DatasetError("entry is set both in [fit] and [model]; keep it in [model]", path=path)
    opts = dict(table)
    try:
        SimulationSettings(**dict(dict(entry=entry), **opts))
    except (NeedleIdError, TypeError, ValueError) as exc:
        raise DatasetError(f"[model]: {exc}", path=path) from None
    return opts
