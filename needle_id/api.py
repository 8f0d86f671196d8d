"""The Python API of the whole chain: ``needle_id.fit(dataset)`` returns a :class:`DatasetFit`.

Example
-------
>>> import needle_id
>>> res = needle_id.fit("datasets/demo-gelatin")            # doctest: +SKIP
>>> res.parameters                                          # doctest: +SKIP
>>> res.tables["table3"]; fig = res.plot(); res.report("reports/demo")  # doctest: +SKIP

The force runners (:func:`needle_id.identify.run_friction`, ``run_cutting``,
``run_relaxation``) and :func:`needle_id.identify.liver.analyse_liver` return
their results in memory the same way when given no output folder.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["fit", "DatasetFit"]


@dataclass(frozen=True, eq=False)
class DatasetFit:
    """Everything :func:`fit` identified from one dataset, in memory.

    Attributes
    ----------
    dataset : str
        Dataset name.
    outcomes : dict
        Stage name -> :class:`~needle_id.pipeline.StageOutcome` (``.result`` is the
        typed stage result of :mod:`needle_id.pipeline.stage_results`).
    warnings : tuple of str
        Insertions that dropped out, failed or skipped stages.
    stages_dir : Path
        Where the stage cache lives (a temporary folder when ``fit`` got no ``out``).
    """

    dataset: str
    outcomes: dict[str, Any]
    warnings: tuple[str, ...]
    stages_dir: Path
    pipeline: Any = field(repr=False)
    _dataset: Any = field(repr=False)
    _keep: Any = field(default=None, repr=False)    # the TemporaryDirectory, alive as long as self

    @property
    def ok(self) -> bool:
        """True when the final fit and the validation finished."""
        return all(self.outcomes.get(n) is not None and self.outcomes[n].status in ("done", "cached")
                   for n in ("final-fit", "validation"))

    def result(self, stage: str) -> Any:
        """The typed result of one stage; raises when the stage did not finish."""
        o = self.outcomes.get(stage)
        if o is None or o.status not in ("done", "cached"):
            raise KeyError(f"stage {stage!r}: {o.message.splitlines()[0] if o and o.message else 'not run'}")
        return o.result

    @property
    def final_fit(self) -> Any:
        """The :class:`~needle_id.pipeline.stage_results.FinalFitResult`."""
        return self.result("final-fit")

    @property
    def values(self) -> dict[str, float]:
        """Fitted K_s, C_s (and any other free field) [SI]."""
        return dict(self.final_fit.values)

    @property
    def parameters(self) -> pd.DataFrame:
        """Every identified parameter in the common layout (see ``PARAMETER_COLUMNS``)."""
        from .identify._fitresult import parameter_table
        from .reports.fit_report import parameter_records

        rows = []
        for r in parameter_records(self.outcomes):
            ci = r.get("ci95")
            rows.append(dict(r, ci95_low=ci[0] if ci else None, ci95_high=ci[1] if ci else None,
                             method=r.get("obtained", "")))
        return parameter_table(rows)

    @property
    def tables(self) -> dict[str, pd.DataFrame]:
        """Tables I, III, IV and the base-force RMSEs as DataFrames."""
        from .reports.fit_report import table1_entry
        from .reports.tables import table1

        out = {"table1": table1([table1_entry(self.dataset, self.outcomes)])}
        val = self.outcomes.get("validation")
        v = val.result if val is not None and val.status in ("done", "cached") else None
        for name in ("table3", "table4", "base_forces"):
            out[name] = pd.DataFrame(getattr(v, name)) if v is not None else pd.DataFrame()
        return out

    def plot(self) -> Any:
        """Measured (mean +- std) and simulated tip deflection of every condition (a figure)."""
        import matplotlib.pyplot as plt

        curves = self.result("validation").curves
        n = max(len(curves), 1)
        cols = min(4, n)
        rows = int(np.ceil(n / cols))
        fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False,
                                 constrained_layout=True)
        for ax, c in zip(axes.flat, curves):
            d, m, s = (np.asarray(c[k], float) for k in ("depth_mm", "measured_mm", "std_mm"))
            ax.fill_between(d, m - s, m + s, color="0.8", label="measured +- std")
            ax.plot(d, m, "k--", lw=1, label="measured mean")
            ax.plot(d, c["simulated_mm"], "C3-", label="model")
            ax.set_title(f"{c['condition']} ({c['role']})", fontsize=9)
            ax.set_xlabel("depth [mm]")
            ax.set_ylabel("deflection [mm]")
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(curves):]:
            ax.set_visible(False)
        axes[0, 0].legend(fontsize=7)
        return fig

    def report(self, out: str | os.PathLike) -> Path:
        """Write the full report (as ``needle-id fit`` does) into the folder ``out`` (atomically)."""
        from .io.atomic import atomic_output_dir
        from .reports.fit_report import write_fit_report

        out = Path(out)
        with atomic_output_dir(out) as tmp:
            write_fit_report(tmp, self._dataset, self.pipeline, self.outcomes,
                             sum(o.seconds for o in self.outcomes.values()), stages_dir=self.stages_dir,
                             warnings=self.warnings)
        return out


def fit(dataset: str | os.PathLike, pipeline: str | os.PathLike | None = None, *,
        out: str | os.PathLike | None = None, force: bool = False, progress: bool = False) -> DatasetFit:
    """Identify every parameter of a raw dataset (the ``needle-id fit`` chain) and return the result.

    Parameters
    ----------
    dataset : path-like
        Raw dataset folder (read-only).
    pipeline : path-like, optional
        Pipeline file (default: the packaged ``paper-protocol.toml``).
    out : path-like, optional
        Folder for the stage cache (``out/stages``; reused by later calls and by
        ``needle-id fit --out``).  ``None``: a temporary folder that lives as long as
        the result.  No report is written; call :meth:`DatasetFit.report`.
    force : bool
        Recompute every stage.
    progress : bool
        Show a progress bar.

    Returns
    -------
    DatasetFit
        Also when a stage failed (``.ok`` is False, ``.warnings`` says why).
    """
    from .pipeline.fit import execute

    keep = None
    if out is None:
        keep = tempfile.TemporaryDirectory(prefix="needle-id-fit-")
        out = keep.name
    ex = execute(dataset, pipeline, Path(out), progress=progress, force=force)
    return DatasetFit(ex.dataset.name, ex.outcomes, ex.warnings, Path(out) / "stages", ex.pipeline,
                      ex.dataset, keep)
