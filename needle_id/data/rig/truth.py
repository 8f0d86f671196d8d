"""Ground truth of the virtual rig: the TOML schema as frozen dataclasses.

A truth file is read with :func:`load_truth`; every table and key is optional
(the defaults below are the demo gelatin rig) and unknown keys are errors.
:func:`truth_to_dict` gives the fully resolved truth, which
:func:`~needle_id.data.rig.synth.synthesize_dataset` writes as ``DIR/truth.toml``.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from ...errors import ParameterError
from ...params import (
    LuGreParams,
    NeedleParams,
    TemplateParams,
    TissueParams,
    needle_preset,
    tissue_preset,
)
from ...model.settings import ModelOptions
from ._schema import build_dataclass as _build

__all__ = [
    "BoardTruth",
    "CameraTruth",
    "CuttingProtocol",
    "EffectsTruth",
    "EncoderTruth",
    "FTSensorTruth",
    "FrictionProtocol",
    "FrictionTruth",
    "InsertionRun",
    "ModelTruth",
    "PhantomTruth",
    "ProtocolTruth",
    "RelaxationProtocol",
    "RelaxationTruth",
    "ScatterTruth",
    "SimulationTruth",
    "TemplateTruth",
    "TissueTruth",
    "Truth",
    "load_truth",
    "truth_from_dict",
    "truth_to_dict",
]


@dataclass(frozen=True)
class FrictionTruth:
    """LuGre friction per unit inserted length (``None`` = the tissue preset's value)."""

    coulomb_N_m: float | None = None
    static_N_m: float | None = None
    stribeck_velocity_m_s: float | None = None
    viscous_Ns_m2: float | None = None
    bristle_stiffness_N_m2: float | None = None
    bristle_damping_Ns_m2: float | None = None


@dataclass(frozen=True)
class TissueTruth:
    """Tissue: a needle-id preset with overrides (``None`` = the preset's value).

    The demo uses the ``gelatin`` preset with ``K_I0_Pa_sqrt_m = 6000``, the
    MODEL-NOTES "usable cutting scale" (deflections of about 17 mm as in the paper).
    """

    preset: str = "gelatin"
    stiffness_Ks_N_m2: float | None = None
    damping_Cs_Ns_m2: float | None = None
    youngs_modulus_Pa: float | None = None
    poisson_ratio: float | None = None
    limiting_crack_speed_m_s: float | None = None
    K_I0_Pa_sqrt_m: float | None = 6000.0
    crack_exponent_m: float | None = None
    friction: FrictionTruth = field(default_factory=FrictionTruth)


@dataclass(frozen=True)
class TemplateTruth:
    """Grid template geometry (Table II values by default)."""

    stiffness_N_m: float = 1.0e8
    length_m: float = 0.02
    distance_m: float = 0.005


@dataclass(frozen=True)
class PhantomTruth:
    """Free-text description of the phantom (copied into the manifest)."""

    tissue: str = "gelatin"
    description: str = "18 % porcine gelatin in a 250 x 100 x 80 mm acrylic box (virtual rig)"
    carrier_mass_kg: float = 0.045


@dataclass(frozen=True)
class RelaxationTruth:
    """Indenter force model: Sneddon flat punch with a Prony relaxation modulus.

    ``E(t) = E_inf (1 + sum_i g_i exp(-t / tau_i))`` with ``E_inf`` the tissue's
    Young's modulus; ``F = 2 a E(t) * d(delta) / (1 - nu^2)`` (hereditary integral).
    """

    indenter_diameter_mm: float = 10.0
    prony_ratios: tuple[float, ...] = (0.9, 0.5, 0.25)
    prony_tau_s: tuple[float, ...] = (0.8, 6.0, 30.0)
    noise_N: float = 0.01
    resolution_N: float = 0.001
    bias_N: float = 0.02
    position_resolution_mm: float = 0.001
    sample_rate_Hz: float = 1000.0
    acceleration_mm_s2: float = 500.0


@dataclass(frozen=True)
class FTSensorTruth:
    """Six-axis force/torque sensor (ATI Nano-class)."""

    sample_rate_Hz: float = 1000.0
    force_noise_N: float = 0.01
    torque_noise_Nm: float = 1.0e-4
    force_resolution_N: float = 0.005
    torque_resolution_Nm: float = 5.0e-5
    bias_force_N: float = 0.015
    bias_torque_Nm: float = 1.5e-4
    drift_force_N_s: float = 5.0e-5
    drift_torque_Nm_s: float = 5.0e-7


@dataclass(frozen=True)
class EncoderTruth:
    """Linear encoder of the insertion stage and the robot's velocity estimate."""

    sample_rate_Hz: float = 500.0
    resolution_mm: float = 0.001
    velocity_filter_samples: int = 5
    acceleration_mm_s2: float = 1000.0
    servo_jitter_mm: float = 0.001


@dataclass(frozen=True)
class BoardTruth:
    """Checkerboard and the calibration poses."""

    inner_corners: tuple[int, int] = (9, 6)
    square_mm: float = 6.0
    n_poses: int = 10
    origin_in_plane_mm: tuple[float, float] = (0.0, 0.0)
    max_tilt_deg: float = 28.0
    jpeg_quality: int = 95


@dataclass(frozen=True)
class CameraTruth:
    """Pinhole camera with Brown-Conrady distortion looking at the needle plane.

    ``rvec``/``tvec_mm`` map needle-plane (board) coordinates ``(x, y, 0)`` [mm]
    to the camera frame (OpenCV convention).  Frame times are in the camera
    clock: ``t_camera = t_daq + clock_offset_s``.
    """

    width_px: int = 1152
    height_px: int = 384
    fps: float = 60.0
    fx_px: float = 2850.0
    fy_px: float = 2852.0
    cx_px: float = 579.1
    cy_px: float = 189.7
    distortion: tuple[float, ...] = (-0.18, 0.35, 4.0e-4, -3.0e-4, 0.0)
    rvec: tuple[float, float, float] = (0.025, -0.018, 0.012)
    tvec_mm: tuple[float, float, float] = (-73.0, -20.0, 400.0)
    clock_offset_s: float = 0.137
    entry_point_mm: tuple[float, float] = (5.0, 14.0)
    insertion_direction: tuple[float, float] = (1.0, 0.0)
    blur_sigma_px: float = 0.9
    noise_std: float = 1.2
    background_gray: float = 196.0
    needle_gray: float = 38.0
    vignetting: float = 0.22
    min_tip_step_mm: float = 0.6
    static_frame_interval_s: float = 0.25
    codec: str = "XVID"
    n_bubbles: int = 14
    side_wall_mm: float = 29.0


@dataclass(frozen=True)
class ScatterTruth:
    """Relative trial-to-trial standard deviations (seeded, per trial)."""

    Ks_rel: float = 0.04
    Cs_rel: float = 0.05
    K_I0_rel: float = 0.02
    friction_rel: float = 0.03


@dataclass(frozen=True)
class SimulationTruth:
    """Simulator settings of the rig (finer than the fits: no inverse crime)."""

    n_modes: int = 8
    step_m: float = 5.0e-5


@dataclass(frozen=True)
class EffectsTruth:
    """Model extensions the rig simulates with (``[effects]``; ``ModelOptions`` fields).

    The names are those of the diagnosis catalogue's parameters
    (``needle_id.diagnose.effects``); every default is the null value (base model).
    Written into the dataset's ``truth.toml`` only when one is not null; no
    pipeline reads it (it is the answer a diagnosis should find).
    """

    template_clearance_m: float = 0.0
    rotation_delay_m: float = 0.0
    rotation_span_m: float = 0.0
    stiffness_gradient_1_m: float = 0.0
    layer_depth_m: float = 0.0
    layer_ratio: float = 1.0
    pre_curvature_1_m: float = 0.0
    base_angle_rad: float = 0.0
    stiffening_1_m2: float = 0.0
    sls_tau_s: float = 0.0
    sls_ratio: float = 0.0

    def options(self) -> dict[str, float]:
        """The non-null values, as ``ModelOptions`` / ``SimulationSettings`` keywords."""
        null = EffectsTruth()
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) != getattr(null, f.name)}


@dataclass(frozen=True)
class ModelTruth:
    """Which model renders the insertions (``[model]``).

    ``callable = "module:function"`` names a truth model following the protocol
    of :mod:`needle_id.data.rig.truth_model` (``docs/datasets.md``); empty
    (default) means needle-id's own simulator.  ``parameters`` is a free table
    handed to that callable unchanged.
    """

    callable: str = ""
    parameters: dict[str, Any] = field(default_factory=dict, hash=False)


@dataclass(frozen=True)
class FrictionProtocol:
    """Sinusoidal friction test inside the already-cut path."""

    trials: int = 1
    f_start_Hz: float = 0.05
    f_end_Hz: float = 0.2
    duration_s: float = 250.0
    amplitude_mm: float = 10.0
    mean_depth_mm: float = 60.0
    pre_velocity_mm_s: float = 10.0
    pause_s: float = 2.0


@dataclass(frozen=True)
class CuttingProtocol:
    """Constant-velocity insertions of a shortened needle."""

    velocities_mm_s: tuple[float, ...] = (5.0, 9.0, 13.0, 16.0, 20.0, 24.0, 28.0, 32.0, 36.0, 40.0)
    trials: int = 3
    depth_mm: float = 40.0
    needle_length_mm: float = 60.0


@dataclass(frozen=True)
class RelaxationProtocol:
    """Indentation ramps and holds."""

    depths_mm: tuple[float, ...] = (5.0, 8.0, 10.0)
    velocity_mm_s: float = 10.0
    hold_s: float = 60.0


@dataclass(frozen=True)
class InsertionRun:
    """One insertion condition, repeated ``repeats`` times."""

    velocity_mm_s: float
    rotations_mm: tuple[float, ...] = ()
    template: bool = False
    repeats: int = 3


_DEFAULT_RUNS = (
    *(InsertionRun(v) for v in (5.0, 10.0, 20.0, 30.0, 40.0, 50.0)),
    InsertionRun(5.0, (40.0,)), InsertionRun(5.0, (80.0,)), InsertionRun(5.0, (40.0, 80.0)),
    InsertionRun(5.0, (), True, 2), InsertionRun(20.0, (), True, 2),
)


@dataclass(frozen=True)
class ProtocolTruth:
    """Which experiments the dataset contains."""

    insertion_depth_mm: float = 140.0
    pre_s: float = 0.8
    post_s: float = 0.5
    friction: FrictionProtocol = field(default_factory=FrictionProtocol)
    cutting: CuttingProtocol = field(default_factory=CuttingProtocol)
    relaxation: RelaxationProtocol = field(default_factory=RelaxationProtocol)
    insertions: tuple[InsertionRun, ...] = _DEFAULT_RUNS
    calibration: bool = True


@dataclass(frozen=True)
class Truth:
    """The complete ground truth of one virtual-rig dataset."""

    name: str = "demo-gelatin"
    description: str = "virtual-rig gelatin phantom, paper protocol (synthetic, known truth)"
    needle: str = "brachytherapy-18G"
    tissue: TissueTruth = field(default_factory=TissueTruth)
    template: TemplateTruth = field(default_factory=TemplateTruth)
    phantom: PhantomTruth = field(default_factory=PhantomTruth)
    relaxation: RelaxationTruth = field(default_factory=RelaxationTruth)
    ft: FTSensorTruth = field(default_factory=FTSensorTruth)
    encoder: EncoderTruth = field(default_factory=EncoderTruth)
    camera: CameraTruth = field(default_factory=CameraTruth)
    board: BoardTruth = field(default_factory=BoardTruth)
    scatter: ScatterTruth = field(default_factory=ScatterTruth)
    simulation: SimulationTruth = field(default_factory=SimulationTruth)
    effects: EffectsTruth = field(default_factory=EffectsTruth)
    model: ModelTruth = field(default_factory=ModelTruth)
    protocol: ProtocolTruth = field(default_factory=ProtocolTruth)

    # ---- resolved model parameter sets ---------------------------------------
    def needle_params(self, length_mm: float | None = None) -> NeedleParams:
        """The needle preset, or the cutting-test needle when ``length_mm`` is given.

        The cutting test of the protocol uses a shortened needle that is rigid
        (a rod with the needle's diameter and bevel), so that its base axial force
        is the axial cutting component plus friction; a flexible one would add
        ``F_c_eta * w'(l)`` (about 15 % for a 60 mm 18G needle in gelatin).
        """
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            n = needle_preset(self.needle)
            if length_mm is not None:
                n = dataclasses.replace(n, length_m=1e-3 * length_mm,
                                        youngs_modulus_Pa=1e4 * n.youngs_modulus_Pa,
                                        printed_area_m2=None, printed_second_moment_m4=None)
        return n

    def tissue_params(self) -> TissueParams:
        """Nominal tissue parameters (preset with the overrides applied)."""
        base = tissue_preset(self.tissue.preset)
        over = {f.name: getattr(self.tissue, f.name) for f in dataclasses.fields(TissueTruth)
                if f.name not in ("preset", "friction") and getattr(self.tissue, f.name) is not None}
        fr = {k: v for k, v in dataclasses.asdict(self.tissue.friction).items() if v is not None}
        friction = dataclasses.replace(base.friction, **fr)
        return dataclasses.replace(base, friction=friction, notes="virtual-rig truth", **over)

    def template_params(self) -> TemplateParams:
        """The grid template."""
        t = self.template
        return TemplateParams(stiffness_N_m=t.stiffness_N_m, length_m=t.length_m, distance_m=t.distance_m)

    def resolved(self) -> Truth:
        """The same truth with every tissue value filled in from the preset."""
        tp = self.tissue_params()
        fr = FrictionTruth(**dataclasses.asdict(tp.friction))
        tt = TissueTruth(preset=self.tissue.preset, stiffness_Ks_N_m2=tp.stiffness_Ks_N_m2,
                         damping_Cs_Ns_m2=tp.damping_Cs_Ns_m2, youngs_modulus_Pa=tp.youngs_modulus_Pa,
                         poisson_ratio=tp.poisson_ratio, limiting_crack_speed_m_s=tp.limiting_crack_speed_m_s,
                         K_I0_Pa_sqrt_m=tp.K_I0_Pa_sqrt_m, crack_exponent_m=tp.crack_exponent_m, friction=fr)
        return dataclasses.replace(self, tissue=tt)


#: top-level keys written by the synthesiser that are not part of the input schema
GENERATED_KEYS = ("seed", "package_version", "generated")


def truth_from_dict(data: dict) -> Truth:
    """Build (and resolve) a :class:`Truth` from a parsed TOML mapping."""
    data = {k: v for k, v in data.items() if k not in GENERATED_KEYS}
    truth = _build(Truth, data, "")
    _check(truth)
    return truth.resolved()


def load_truth(path: str | Path) -> Truth:
    """Read a truth TOML file (an input file or a dataset's written ``truth.toml``).

    Parameters
    ----------
    path : str or Path
        The TOML file.

    Returns
    -------
    Truth
        Resolved truth; keys written by the synthesiser (``seed``,
        ``package_version``, ``[generated]``) are ignored.

    Raises
    ------
    ParameterError
        For unknown keys, wrong types or invalid values.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{path}: cannot read the truth file: {exc}") from None
    try:
        return truth_from_dict(data)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None


def _check(t: Truth) -> None:
    p = t.protocol
    if len(t.relaxation.prony_ratios) != len(t.relaxation.prony_tau_s):
        raise ParameterError("truth: relaxation.prony_ratios and prony_tau_s must have equal length")
    if len(t.camera.distortion) not in (4, 5, 8):
        raise ParameterError("truth: camera.distortion must have 4, 5 or 8 coefficients")
    if p.friction.mean_depth_mm - p.friction.amplitude_mm <= 0:
        raise ParameterError("truth: protocol.friction mean_depth_mm must exceed amplitude_mm")
    for r in p.insertions:
        if r.velocity_mm_s <= 0 or r.repeats < 1:
            raise ParameterError(f"truth: insertion run {r}: velocity must be > 0 and repeats >= 1")
    for v in (t.camera.fps, t.ft.sample_rate_Hz, t.encoder.sample_rate_Hz, t.relaxation.sample_rate_Hz):
        if v <= 0:
            raise ParameterError("truth: sample rates and fps must be > 0")
    t.tissue_params()
    try:
        ModelOptions(**t.effects.options())
    except ParameterError as exc:
        raise ParameterError(f"truth: [effects] {exc}") from None
    LuGreParams(**{k: v for k, v in dataclasses.asdict(t.tissue_params().friction).items()})
    if not isinstance(t.model.parameters, dict):
        raise ParameterError("truth: [model] parameters must be a table")
    if t.model.callable:
        from .truth_model import resolve_truth_model
        resolve_truth_model(t.model.callable)


def truth_to_dict(truth: Truth) -> dict[str, Any]:
    """The truth as plain nested dicts and lists (``None`` dropped), ready for TOML."""
    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if x is not None}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    out = clean(dataclasses.asdict(truth))
    if not truth.effects.options():
        del out["effects"]          # base-model datasets keep their truth.toml unchanged
    if not truth.model.callable and not truth.model.parameters:
        del out["model"]
    return out
