"""The dataset manifest (``manifest.toml``, schema version 1, see ``docs/datasets.md``).

Every key is type-checked; an error names the manifest file and the key path,
e.g. ``experiments[3].settings.velocity_mm_s`` (experiment indices count from 0,
in the order of the ``[[experiments]]`` tables).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from ..errors import DatasetError, NeedleIdError
from ..io.toml import TOMLDecodeError, read_toml
from ..params import NeedleParams, TemplateParams, needle_preset, needle_preset_names

__all__ = [
    "SCHEMA_VERSION",
    "MANIFEST_NAME",
    "KindSpec",
    "EXPERIMENT_KINDS",
    "CameraSpec",
    "ExperimentSpec",
    "Manifest",
    "read_manifest",
]

#: The manifest schema version this module reads.
SCHEMA_VERSION = 1
#: File name of the manifest inside a dataset folder.
MANIFEST_NAME = "manifest.toml"

# value types of the schema: name -> description used in messages
_TYPES = {
    "num": "a finite number", "pos": "a finite number > 0", "nonneg": "a finite number >= 0",
    "int": "an integer >= 0", "bool": "true or false", "str": "a non-empty string",
    "numlist": "a list of finite numbers", "corners": "a list of two integers >= 2",
    "vec2": "a list of two finite numbers",
}
_UNIT_SUFFIXES = ("_m", "_mm", "_mm_s", "_m_s", "_Pa", "_Hz", "_s", "_deg", "_N", "_N_m",
                  "_kg_m3", "_Nm", "_rad")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class KindSpec:
    """Files and settings of one experiment kind.

    Parameters
    ----------
    files : tuple of str
        The file keys every experiment of this kind must give.
    required : mapping
        Required settings, ``name -> type`` (type names of the manifest schema).
    optional : mapping
        Known optional settings, ``name -> type``.
    """

    files: tuple[str, ...]
    required: Mapping[str, str] = field(hash=False)
    optional: Mapping[str, str] = field(default_factory=dict, hash=False)


#: The experiment kinds of the paper's Section IV protocol (``docs/datasets.md``).
EXPERIMENT_KINDS: Mapping[str, KindSpec] = {
    "friction": KindSpec(("ft", "robot"), dict(
        f_start_Hz="pos", f_end_Hz="pos", duration_s="pos", amplitude_mm="pos",
        mean_depth_mm="nonneg")),
    "cutting": KindSpec(("ft", "robot"), dict(velocity_mm_s="pos", trial="int", needle_length_mm="pos"),
                        dict(depth_mm="pos")),
    "relaxation": KindSpec(("force",), dict(depth_mm="pos", velocity_mm_s="pos", hold_s="pos"),
                           dict(indenter="str", indenter_diameter_mm="pos")),
    "insertion": KindSpec(("ft", "robot", "frames", "frame_times"), dict(
        velocity_mm_s="pos", depth_mm="pos", rotations_mm="numlist", template="bool", repeat="int")),
    "calibration": KindSpec(("images",), dict(
        board="str", inner_corners="corners", square_mm="pos", plane_image="str")),
}

_TOP_KEYS = ("schema_version", "name", "description", "phantom", "needle", "template", "camera",
             "experiments")
_PHANTOM = dict(tissue="str", description="str", youngs_modulus_Pa="pos", poisson_ratio="num")
_NEEDLE = dict(name="str", youngs_modulus_Pa="pos", length_m="pos", density_kg_m3="pos",
               outer_radius_m="pos", inner_radius_m="nonneg", bevel_angle_deg="pos",
               cutting_width_m="pos")
_NEEDLE_REQUIRED = ("youngs_modulus_Pa", "length_m", "density_kg_m3", "outer_radius_m")
_TEMPLATE = dict(stiffness_N_m="pos", length_m="pos", distance_m="nonneg")
_CAMERA = dict(calibration="str", entry_point_mm="vec2", insertion_direction="vec2")
_EXPERIMENT_KEYS = ("id", "kind", "files", "settings", "description")


@dataclass(frozen=True)
class CameraSpec:
    """The ``[camera]`` table.

    Parameters
    ----------
    calibration : str or None
        Id of the ``calibration`` experiment, ``None`` for ``"none"`` or absent.
    entry_point_mm : tuple of float or None
        Insertion entry point in board (needle-plane) coordinates [mm].
    insertion_direction : tuple of float or None
        Insertion direction in board coordinates, normalised to unit length.
    """

    calibration: str | None = None
    entry_point_mm: tuple[float, float] | None = None
    insertion_direction: tuple[float, float] | None = None


@dataclass(frozen=True)
class ExperimentSpec:
    """One ``[[experiments]]`` table of the manifest.

    Parameters
    ----------
    index : int
        Position in the manifest (0-based), as used in key paths.
    id, kind : str
        Unique experiment id and its kind (a key of :data:`EXPERIMENT_KINDS`).
    files : mapping
        File key -> absolute path inside the dataset folder (a tuple of paths
        when ``images`` is given as a list).
    settings : mapping
        Settings in the manifest's units (lists become tuples).
    description : str
        Optional free text.
    """

    index: int
    id: str
    kind: str
    files: Mapping[str, Path | tuple[Path, ...]] = field(hash=False)
    settings: Mapping[str, Any] = field(hash=False)
    description: str = ""

    @property
    def key(self) -> str:
        """Key path of this experiment in the manifest, e.g. ``experiments[3]``."""
        return f"experiments[{self.index}]"


@dataclass(frozen=True)
class Manifest:
    """A parsed and checked ``manifest.toml``.

    Parameters
    ----------
    path : Path
        The manifest file.
    root : Path
        The dataset folder (the manifest's folder).
    schema_version : int
        Always :data:`SCHEMA_VERSION`.
    name, description : str
        Dataset name and free text.
    phantom : mapping
        ``tissue``, ``description``, ``youngs_modulus_Pa``, ``poisson_ratio``
        (``None`` when absent) plus any extra keys.
    needle : NeedleParams or None
        The needle in SI units (``None`` only when parsed leniently and invalid).
    needle_preset : str or None
        The preset it was built from, if any.
    template : TemplateParams or None
        The grid template, ``None`` without a ``[template]`` table.
    camera : CameraSpec
        The ``[camera]`` table.
    experiments : tuple of ExperimentSpec
        The experiments in manifest order.
    """

    path: Path
    root: Path
    schema_version: int
    name: str
    description: str
    phantom: Mapping[str, Any] = field(hash=False)
    needle: NeedleParams | None
    needle_preset: str | None
    template: TemplateParams | None
    camera: CameraSpec
    experiments: tuple[ExperimentSpec, ...]


class _Checker:
    """Type checks that collect :class:`DatasetError` s naming the manifest and key path."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.errors: list[DatasetError] = []

    def fail(self, key: str, message: str) -> None:
        self.errors.append(DatasetError(f"{key}: {message}", path=self.path))

    def value(self, key: str, value: Any, kind: str) -> tuple[bool, Any]:
        """Check ``value`` against the schema type ``kind``; returns (ok, converted value)."""
        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        ok = False
        out: Any = value
        if kind in ("num", "pos", "nonneg"):
            ok = number(value) and (kind == "num" or value > 0 or (kind == "nonneg" and value == 0))
            out = float(value) if ok else value
        elif kind == "int":
            ok = isinstance(value, int) and not isinstance(value, bool) and value >= 0
        elif kind == "bool":
            ok = isinstance(value, bool)
        elif kind == "str":
            ok = isinstance(value, str) and value.strip() != ""
        elif kind in ("numlist", "vec2"):
            ok = isinstance(value, list) and all(number(v) for v in value)
            ok = ok and (kind == "numlist" or len(value) == 2)
            out = tuple(float(v) for v in value) if ok else value
        elif kind == "corners":
            ok = (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, int) and not isinstance(v, bool) and v >= 2 for v in value))
            out = tuple(value) if ok else value
        if not ok:
            self.fail(key, f"must be {_TYPES[kind]}, got {value!r} ({type(value).__name__})")
        return ok, out

    def table(self, key: str, value: Any, schema: Mapping[str, str], *, closed: bool,
              required: tuple[str, ...] = ()) -> dict[str, Any]:
        """Check a TOML table; unknown keys are errors when ``closed``."""
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {value!r} ({type(value).__name__})")
            return {}
        out: dict[str, Any] = {}
        for name in required:
            if name not in value:
                self.fail(key, f"missing required key '{name}'")
        for name, v in value.items():
            sub = f"{key}.{name}"
            if name in schema:
                ok, conv = self.value(sub, v, schema[name])
                if ok:
                    out[name] = conv
            elif closed:
                self.fail(sub, f"unknown key; expected one of {', '.join(schema)}")
            else:
                conv = self.extra(sub, name, v)
                if conv is not None:
                    out[name] = conv
        return out

    def extra(self, key: str, name: str, value: Any) -> Any:
        """An extra (free-form) key: a scalar or list; a unit-suffixed key must be numeric."""
        if name.endswith(_UNIT_SUFFIXES):
            ok, conv = self.value(key, value, "numlist" if isinstance(value, list) else "num")
            return conv if ok else None
        if isinstance(value, (str, int, float, bool)):
            return value
        if isinstance(value, list) and all(isinstance(v, (str, int, float, bool)) for v in value):
            return tuple(value)
        self.fail(key, f"must be a string, number, boolean or a list of them, got {type(value).__name__}")
        return None

    def rel_path(self, key: str, root: Path, value: Any) -> Path | None:
        """Resolve a relative file path; it must stay inside the dataset folder."""
        if not isinstance(value, str) or not value.strip():
            self.fail(key, f"must be a path relative to the dataset folder, got {value!r}")
            return None
        pure = PurePosixPath(value.replace("\\", "/"))
        norm = os.path.normpath(str(pure))
        if pure.is_absolute() or Path(value).is_absolute() or norm == ".." or norm.startswith("../"):
            self.fail(key, f"{value!r} points outside the dataset folder (paths are relative to it)")
            return None
        return root / norm


def _read_toml(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise DatasetError("no such file or folder", path=path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError("manifest not found (a dataset folder needs a manifest.toml)", path=path)
    try:
        return read_toml(path)
    except TOMLDecodeError as exc:
        raise DatasetError(f"invalid TOML: {exc}", path=path) from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not UTF-8 text: {exc}", path=path) from None


def _needle(chk: _Checker, raw: Any) -> tuple[NeedleParams | None, str | None]:
    if raw is None:
        chk.fail("needle", "missing [needle] table (give a preset or the needle fields)")
        return None, None
    schema = dict(_NEEDLE, preset="str")
    preset = raw.get("preset") if isinstance(raw, dict) else None
    fields = chk.table("needle", raw, schema, closed=True,
                       required=() if preset is not None else _NEEDLE_REQUIRED)
    preset = fields.pop("preset", None)
    n_errors = len(chk.errors)
    if preset is not None and preset not in needle_preset_names():
        chk.fail("needle.preset", f"unknown needle preset {preset!r}; choose one of "
                                  f"{', '.join(needle_preset_names())} or give the needle fields")
    if len(chk.errors) > n_errors or (preset is None and any(k not in fields for k in _NEEDLE_REQUIRED)):
        return None, preset
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if preset is not None:
                base = needle_preset(preset)
                if any(k in fields for k in ("outer_radius_m", "inner_radius_m")):
                    base = dataclasses.replace(base, printed_area_m2=None, printed_second_moment_m4=None)
                return dataclasses.replace(base, **fields), preset
            fields.setdefault("name", "manifest-needle")
            return NeedleParams(**fields), None
    except NeedleIdError as exc:
        chk.fail("needle", str(exc))
        return None, preset


def _camera(chk: _Checker, raw: Any, calib_ids: set[str]) -> CameraSpec:
    if raw is None:
        return CameraSpec()
    cam = chk.table("camera", raw, _CAMERA, closed=True)
    calib = cam.get("calibration")
    if calib == "none":
        calib = None
    elif calib is not None and calib not in calib_ids:
        chk.fail("camera.calibration", f"{calib!r} is not the id of a calibration experiment "
                                       f"(have: {', '.join(sorted(calib_ids)) or 'none'}); or use \"none\"")
    direction = cam.get("insertion_direction")
    if direction is not None:
        norm = math.hypot(*direction)
        if norm == 0:
            chk.fail("camera.insertion_direction", "must not be the zero vector")
            direction = None
        else:
            direction = (direction[0] / norm, direction[1] / norm)
    return CameraSpec(calib, cam.get("entry_point_mm"), direction)


def _experiment(chk: _Checker, root: Path, index: int, raw: Any, seen: set[str]) -> ExperimentSpec | None:
    key = f"experiments[{index}]"
    n_errors = len(chk.errors)
    if not isinstance(raw, dict):
        chk.fail(key, f"must be a table, got {type(raw).__name__}")
        return None
    for name in raw:
        if name not in _EXPERIMENT_KEYS:
            chk.fail(f"{key}.{name}", f"unknown key; expected one of {', '.join(_EXPERIMENT_KEYS)}")
    for name in ("id", "kind", "files", "settings"):
        if name not in raw:
            chk.fail(key, f"missing required key '{name}'")
    exp_id, kind = raw.get("id"), raw.get("kind")
    if "id" in raw and chk.value(f"{key}.id", exp_id, "str")[0]:
        if not _ID_RE.match(exp_id):
            chk.fail(f"{key}.id", f"{exp_id!r}: use letters, digits, '.', '_' and '-' only")
        elif exp_id in seen:
            chk.fail(f"{key}.id", f"duplicate experiment id {exp_id!r}")
        seen.add(exp_id)
    if "description" in raw:
        chk.value(f"{key}.description", raw["description"], "str")
    if "kind" in raw and chk.value(f"{key}.kind", kind, "str")[0] and kind not in EXPERIMENT_KINDS:
        chk.fail(f"{key}.kind", f"unknown experiment kind {kind!r}; expected one of "
                                f"{', '.join(EXPERIMENT_KINDS)}")
    spec = EXPERIMENT_KINDS.get(kind) if isinstance(kind, str) else None
    files: dict[str, Path | tuple[Path, ...]] = {}
    settings: dict[str, Any] = {}
    if spec is not None and "files" in raw:
        raw_files = raw["files"]
        if not isinstance(raw_files, dict):
            chk.fail(f"{key}.files", f"must be a table, got {type(raw_files).__name__}")
            raw_files = {}
        for name in spec.files:
            if name not in raw_files:
                chk.fail(f"{key}.files", f"missing file '{name}' (a {kind} experiment needs "
                                         f"{', '.join(spec.files)})")
        for name, value in raw_files.items():
            sub = f"{key}.files.{name}"
            if name not in spec.files:
                chk.fail(sub, f"unknown file key for a {kind} experiment; expected {', '.join(spec.files)}")
            elif name == "images" and isinstance(value, list):
                paths = [chk.rel_path(f"{sub}[{i}]", root, v) for i, v in enumerate(value)]
                if not value:
                    chk.fail(sub, "must name a folder or a non-empty list of image files")
                elif all(p is not None for p in paths):
                    files[name] = tuple(p for p in paths if p is not None)
            else:
                resolved = chk.rel_path(sub, root, value)
                if resolved is not None:
                    files[name] = resolved
    if spec is not None and "settings" in raw:
        for name in spec.required:
            if isinstance(raw["settings"], dict) and name not in raw["settings"]:
                chk.fail(f"{key}.settings", f"missing required setting '{name}' (a {kind} experiment "
                                            f"needs {', '.join(spec.required)})")
        settings = chk.table(f"{key}.settings", raw["settings"], {**spec.required, **spec.optional},
                             closed=False)
        depth = settings.get("depth_mm")
        for r in settings.get("rotations_mm", ()) if kind == "insertion" else ():
            if depth is not None and not 0.0 <= r <= depth:
                chk.fail(f"{key}.settings.rotations_mm", f"rotation depth {r:g} mm outside [0, depth_mm = "
                                                         f"{depth:g}]")
    if len(chk.errors) > n_errors:
        return None
    return ExperimentSpec(index, exp_id, kind, files, settings, raw.get("description", ""))


def read_manifest(path: str | os.PathLike[str], *, errors: list[DatasetError] | None = None) -> Manifest:
    """Read and check a dataset manifest.

    Parameters
    ----------
    path : path-like
        The ``manifest.toml`` file or the dataset folder holding it.
    errors : list, optional
        When given, problems that leave the rest of the manifest usable are
        appended to it instead of raised, and experiments with problems are
        left out of the returned manifest (used by ``validate_dataset``).

    Returns
    -------
    Manifest

    Raises
    ------
    DatasetError
        Naming the manifest file and the key path of the (first) problem.
    """
    path = Path(path)
    mpath = (path / MANIFEST_NAME if path.is_dir() else path).absolute()
    raw = _read_toml(mpath)
    chk = _Checker(mpath)
    root = mpath.parent
    version = raw.get("schema_version")
    if version is None:
        raise DatasetError("missing schema_version (this needle-id reads schema_version = 1)", path=mpath)
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetError(f"schema_version: must be an integer, got {version!r}", path=mpath)
    if version != SCHEMA_VERSION:
        raise DatasetError(f"schema_version: unsupported version {version}; this needle-id reads "
                           f"version {SCHEMA_VERSION}", path=mpath)
    for name in raw:
        if name not in _TOP_KEYS:
            chk.fail(name, f"unknown top-level key; expected one of {', '.join(_TOP_KEYS)}")
    name = raw.get("name")
    if name is None:
        chk.fail("name", "missing required key 'name'")
    elif not chk.value("name", name, "str")[0]:
        name = None
    description = raw.get("description", "")
    if "description" in raw and not chk.value("description", description, "str")[0]:
        description = ""
    phantom = {k: None for k in ("tissue", "description", "youngs_modulus_Pa", "poisson_ratio")}
    if "phantom" in raw:
        phantom.update(chk.table("phantom", raw["phantom"], _PHANTOM, closed=False))
    needle, preset = _needle(chk, raw.get("needle"))
    template = None
    if "template" in raw:
        tpl = chk.table("template", raw["template"], _TEMPLATE, closed=True)
        try:
            template = TemplateParams(**tpl)
        except NeedleIdError as exc:  # pragma: no cover - ranges are checked above
            chk.fail("template", str(exc))
    raw_exps = raw.get("experiments", [])
    experiments: list[ExperimentSpec] = []
    if not isinstance(raw_exps, list):
        chk.fail("experiments", "must be an array of tables ([[experiments]])")
        raw_exps = []
    seen: set[str] = set()
    for i, item in enumerate(raw_exps):
        exp = _experiment(chk, root, i, item, seen)
        if exp is not None:
            experiments.append(exp)
    calib_ids = {e.get("id") for e in raw_exps if isinstance(e, dict) and e.get("kind") == "calibration"}
    camera = _camera(chk, raw.get("camera"), {c for c in calib_ids if isinstance(c, str)})
    if errors is None and chk.errors:
        raise chk.errors[0]
    if errors is not None:
        errors.extend(chk.errors)
    return Manifest(path=mpath, root=root, schema_version=version, name=name or root.name,
                    description=description,
                    phantom=phantom, needle=needle, needle_preset=preset, template=template,
                    camera=camera, experiments=tuple(experiments))
