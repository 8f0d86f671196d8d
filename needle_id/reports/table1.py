"""Table I across datasets from the reports ``needle-id fit`` wrote (one place builds Table I rows:
:func:`needle_id.reports.fit_report.table1_entry`, stored in each ``params.json``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import pandas as pd

from ..errors import DatasetError
from ..io import atomic_output_dir
from .formats import to_latex, to_markdown
from .tables import table1

__all__ = ["table1_from_reports", "write_table1"]


def table1_from_reports(datasets: Sequence[str | Path], reports: str | Path = "reports") -> pd.DataFrame:
    """Table I with one row per dataset, read from ``<reports>/<dataset-name>/params.json``."""
    from ..data import open_dataset

    rows = []
    for d in datasets:
        ds = open_dataset(d)
        params = Path(reports) / ds.name / "params.json"
        if not params.exists():
            raise DatasetError(f"no fitted parameters for '{ds.name}' (run 'needle-id fit {d}' first)",
                               path=params)
        entry = json.loads(params.read_text()).get("table1")
        if entry is None:
            raise DatasetError(f"written by an older needle-id; rerun 'needle-id fit {d}'", path=params)
        rows.append(entry)
    return table1(rows)


def write_table1(df: pd.DataFrame, out: str | Path) -> Path:
    """Write Table I as CSV, Markdown and LaTeX into the folder ``out`` (atomically)."""
    out = Path(out)
    with atomic_output_dir(out) as tmp:
        df.to_csv(tmp / "table1.csv", index=False)
        (tmp / "table1.md").write_text(to_markdown(df))
        (tmp / "table1.tex").write_text(to_latex(df, caption="Identified model parameters", label="tab:table1"))
    return out
