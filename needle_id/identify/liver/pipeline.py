"""Dataset-level entry point :func:`analyse_liver`: every trial, failures recorded, results written."""

from __future__ import annotations

import os
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ...errors import DatasetError
from .punctures import _PUNCTURE_COLUMNS
from .report import _write
from .settings import DEFAULT_OUT, QUANTITIES, LiverSettings
from .summary import LiverAnalysis, _not_identifiable
from .force_diagnosis import diagnose_trial_forces
from .trial import analyse_liver_trial


__all__ = ["analyse_liver"]


def _list_trials(root: Path) -> tuple[list[Any], list[dict[str, Any]]]:
    """Sampled trials of the dataset; a trial whose metadata cannot be read is a failure."""
    from ...data.adapters.liver import N_SAMPLED, LiverTrial, open_liver_dataset

    try:
        return list(open_liver_dataset(root).trials("sampled")), []
    except DatasetError:
        if not Path(root).is_dir():
            raise
    # a sampled trial's JSON is unreadable: list the folders one by one
    from ...data.adapters.liver import read_metadata

    trials, failed = [], []
    for idx in range(N_SAMPLED):
        folder = Path(root) / f"Data{idx}"
        if not folder.is_dir():
            continue
        liver = 1 if idx <= 19 else 2
        try:
            meta = read_metadata(folder)
        except DatasetError as exc:
            failed.append({"trial": folder.name, "index": idx, "liver": liver,
                           "status": "failed", "reason": f"DatasetError: {exc}"})
            continue
        trials.append(LiverTrial(name=folder.name, index=idx, kind="sampled", liver=liver,
                                 folder=folder, metadata=meta))
    if not trials and not failed:
        raise DatasetError("no sampled DataN trial folders", path=root)
    return trials, failed



def _flat(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return ";".join(str(x) for x in v)
    return v


def analyse_liver(root: str | os.PathLike = "../shared/real/liver-axial-force",
                  out_dir: str | os.PathLike | None = DEFAULT_OUT, *,
                  settings: LiverSettings | None = None, example: str = "Data8") -> LiverAnalysis:
    """Analyse every sampled trial of the liver dataset and write the results.

    Parameters
    ----------
    root : path-like
        The ``liver-axial-force`` folder (only read).
    out_dir : path-like or None
        Result folder, written atomically (``trials.csv``, ``punctures.csv``,
        ``summary.csv``, ``summary.md``, ``report.md``, ``parameters.json``, plots);
        ``None`` writes nothing.
    settings : LiverSettings, optional
        Analysis settings.
    example : str
        Trial shown in ``example_trial.png`` (the first successful trial if it fails
        or is absent).

    Returns
    -------
    LiverAnalysis

    Raises
    ------
    DatasetError
        If ``root`` is not a folder or holds no sampled trial.  Failures of single
        trials never raise: they are recorded in the per-trial table.
    """
    t_start = time.perf_counter()
    cfg = settings or LiverSettings()
    root = Path(root)
    trials, failed = _list_trials(root)
    rows: list[dict[str, Any]] = list(failed)
    puncts: list[pd.DataFrame] = []
    ex_traces = None
    names = [tr.name for tr in trials]
    ex_name = example if example in names else None
    for tr in trials:
        base = {"trial": tr.name, "index": tr.index, "liver": tr.liver}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                row, p, traces = analyse_liver_trial(tr, cfg, keep_traces=True)
                row.update(diagnose_trial_forces(traces))       # force-side diagnosis (issue 11)
                if ex_name not in (None, tr.name):
                    traces = None
            except Exception as exc:  # noqa: BLE001 -- a trial must never stop the pipeline
                where = traceback.extract_tb(exc.__traceback__)[-1]
                rows.append({**base, "status": "failed",
                             "reason": f"{type(exc).__name__}: {exc} "
                                       f"({Path(where.filename).name}:{where.lineno})"})
                continue
        if traces is not None and ex_traces is None:
            ex_traces, ex_name = traces, tr.name
        msgs = sorted({str(w.message) for w in caught})
        rows.append({**base, "status": "ok", "reason": "", **row, "warnings": " | ".join(msgs)})
        puncts.append(p)
    frame = pd.DataFrame(rows).sort_values("index").set_index("trial")
    for q in QUANTITIES:
        if q not in frame:
            frame[q] = np.nan
    frame = frame.apply(lambda c: c.map(_flat) if c.dtype == object else c)
    cols = ["index", "liver", "status", "reason"]
    frame = frame[cols + [c for c in frame.columns if c not in cols]]
    pcols = ["trial", "liver"] + _PUNCTURE_COLUMNS
    pframe = (pd.concat(puncts, ignore_index=True)[pcols] if puncts
              else pd.DataFrame(columns=pcols))
    result = LiverAnalysis(root=root, out_dir=None if out_dir is None else Path(out_dir),
                           _trials=frame, _punctures=pframe, not_identifiable=_not_identifiable(),
                           runtime_s=0.0, settings=cfg, _example=ex_traces)
    # analysis time (without writing); frozen dataclass, set once before anyone sees it
    object.__setattr__(result, "runtime_s", time.perf_counter() - t_start)
    if out_dir is not None:
        _write(result, Path(out_dir), trials)
    return result
