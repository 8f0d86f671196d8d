"""``needle_id.diagnose(...)``: the whole diagnosis from Python."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import pandas as pd

from ..errors import DatasetError, ParameterError
from ..identify.problem import DeflectionMeasurement
from .attribution import Attribution, attribute
from .effects import Effect, get_effects
from .fitdir import load_fit
from .howfar import gap_table
from .localise import SLICES, noise_floor_gap, residual_map, slice_stats
from .model_adapter import ExtendedModel, ModelSpec
from .result import Diagnosis
from .streams import deflection_residuals, force_residuals, submodel_summary
from .structure import residual_structure
from .summary import plain_summary

__all__ = ["diagnose", "run_diagnosis"]


def run_diagnosis(spec: ModelSpec, values: Mapping[str, float], bounds: Mapping[str, tuple[float, float]],
                  measurements: Sequence[DeflectionMeasurement], roles: Mapping[str, str],
                  effects: Sequence[Effect] | None = None, *, dataset: Any = None,
                  stages: Mapping[str, Any] | None = None, workers: int | Any = 2, name: str = "",
                  fit_dir: Path | None = None, messages: Sequence[str] = (),
                  progress: Callable[[str], None] | None = None, **attribute_kw: Any) -> Diagnosis:
    """Localise, attribute and measure the gap for a base model and measured conditions.

    Parameters
    ----------
    spec : ModelSpec
        Base model (its tissue holds the fitted values).
    values, bounds : mapping
        Fitted free tissue fields (start of every refit) and their bounds.
    measurements, roles
        Measured conditions and ``"calibration"``/``"validation"`` per condition name.
    effects : sequence of Effect, optional
        Candidates (default: every implemented one).
    dataset : Dataset, optional
        For the base-force stream (raw robot and force files).
    stages : mapping, optional
        Stored stage results (sub-model stream).
    workers : int or concurrent.futures.Executor
        Processes for the candidate refits, or an executor to send them to (``needle-id diagnose``
        and ``needle-id batch``: the Dask cluster's).
    """
    t0 = time.perf_counter()
    msgs = list(messages)
    effects = tuple(effects) if effects is not None else get_effects(None)[0]
    base = ExtendedModel(spec)
    vals = [values[f] for f in spec.free]
    table = deflection_residuals(base, vals, {}, measurements, roles)
    gaps = noise_floor_gap(table)
    slices = {b: slice_stats(table, b, by_role=True) for b in SLICES}
    struct = residual_structure(table)
    forces = force_residuals(dataset, base, vals, measurements, roles) if dataset is not None else pd.DataFrame()
    subs = submodel_summary(stages or {})
    att: Attribution | None = None
    how = None
    att_msg = ""
    if not any(r == "validation" for r in roles.values()):
        att_msg = ("Attribution skipped: the dataset has no held-out insertions (every condition calibrates); "
                   "make the pipeline's [calibration] select fewer insertions so some are held out.")
        msgs.append(att_msg)
    elif not any(r == "calibration" for r in roles.values()):
        att_msg = "Attribution skipped: no calibration insertions."
        msgs.append(att_msg)
    elif not effects:
        att_msg = "Attribution skipped: no implemented effect selected."
        msgs.append(att_msg)
    else:
        try:
            att = attribute(spec, effects, measurements, roles, dict(values), dict(bounds), workers=workers,
                            progress=progress, **attribute_kw)
            msgs += att.messages
            how = gap_table(att, measurements)
        except Exception as exc:  # the localisation is still reported
            att_msg = f"Attribution failed: {type(exc).__name__}: {exc}"
            msgs.append(att_msg)
    summary = plain_summary(table, gaps, struct, forces, subs, att, att_msg)
    # the attribution's total counts its reference Jacobians and its discarded preliminary refit too
    n_calls = base.n_calls + (att.n_calls if att else 0)
    return Diagnosis(dataset=name, fit_dir=Path(fit_dir) if fit_dir else Path("."), summary=summary, residuals=table,
                     gaps=gaps, slices=slices, residual_map=residual_map(table), structure=struct,
                     forces=forces, submodels=subs, attribution=att,
                     howfar=how, messages=msgs, measurements=tuple(measurements),
                     seconds=time.perf_counter() - t0, n_calls=n_calls)


def diagnose(dataset: str | Path, fit: str | Path | None = None, effects: str | Sequence[str] | None = None, *,
             workers: int | Any = 2, pipeline: str | Path | None = None, run_fit: bool = False,
             joint_streams: bool = False, progress: Callable[[str], None] | None = None,
             **attribute_kw: Any) -> Diagnosis:
    """Diagnose the sim-to-real gap of a fitted dataset.

    Parameters
    ----------
    dataset : path
        Raw dataset folder.
    fit : path, optional
        Output folder of ``needle-id fit`` (default ``reports/<dataset-name>``).
    effects : str or sequence of str, optional
        Catalogue names (comma-separated string allowed); default every implemented effect.
        Pending effects are reported and skipped; an unknown name raises ``ParameterError``.
    workers : int or concurrent.futures.Executor
        Processes for the candidate refits, or an executor to send them to (``needle-id diagnose``
        and ``needle-id batch``: the Dask cluster's).
    pipeline : path, optional
        The pipeline file the fit was made with (default ``pipelines/paper-protocol.toml``).
    run_fit : bool
        Run ``needle-id fit`` first when ``fit`` holds no finished fit.
    joint_streams : bool
        Score the candidates jointly on the depth stream (camera tip depth against the
        robot's) and the base forces as well as the tip deflection
        (:func:`~needle_id.diagnose.evidence.recorded_streams`; docs/diagnosis.md, section 3).

    Examples
    --------
    >>> from needle_id.diagnose import diagnose                          # doctest: +SKIP
    >>> d = diagnose("datasets/demo-gelatin", "reports/demo-gelatin")    # doctest: +SKIP
    >>> print(d.summary); d.to_pandas(); d.plot()                        # doctest: +SKIP
    """
    from ..data import open_dataset

    eff, msgs = get_effects(effects)
    ds = open_dataset(dataset)
    fit_dir = Path(fit) if fit is not None else Path("reports") / ds.name
    if not (fit_dir / "stages" / "final-fit" / "stage.json").exists():
        if not run_fit:
            raise DatasetError(f"no finished 'needle-id fit' output for '{ds.name}' in {fit_dir}: run "
                               f"'needle-id fit {dataset} --out {fit_dir}' first, or pass run_fit=True "
                               f"(--run-fit)", path=fit_dir)
        from ..pipeline.fit import run_fit as _run_fit

        run = _run_fit(dataset, pipeline, fit_dir, progress=progress is not None)
        if "final-fit" not in run.outcomes or run.outcomes["final-fit"].status not in ("done", "cached"):
            raise DatasetError(f"'needle-id fit' did not finish the final fit of '{ds.name}'", path=fit_dir)
    if effects is not None and not eff and not msgs:
        raise ParameterError("no effect selected")
    fi = load_fit(dataset, fit_dir, pipeline)
    if attribute_kw.get("upstream") is None:
        attribute_kw["upstream"] = fi.upstream
    for e in eff:
        if e.upstream and e.upstream not in attribute_kw["upstream"]:
            msgs = list(msgs) + [f"the {e.upstream} stage's uncertainty is not known (one {e.upstream} trial and no "
                                 f"cutting trials to show its trial-to-trial scatter, or a stage without standard "
                                 f"errors): {e.name!r} is tested against that stage's value as if it were exact"]
    if joint_streams and "streams" not in attribute_kw:
        from .evidence import recorded_streams

        attribute_kw["streams"], smsgs = recorded_streams(fi.dataset, fit_dir, fi.measurements)
        msgs = list(msgs) + smsgs
    return run_diagnosis(fi.spec, fi.values, fi.bounds, fi.measurements, fi.roles, eff, dataset=fi.dataset,
                         stages=fi.stages, workers=workers, name=ds.name, fit_dir=fit_dir, messages=msgs,
                         progress=progress, **attribute_kw)
